"""dpsr depth: the geometric prior on synthetic data, the artifact's resume and no-op behaviour, bad input."""

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import open_artifact
from stages.common.datasets import load_ground_truth
from stages.common.errors import DpsrInputError
from stages.common.frames import FrameOptions, load_frames
from stages.common.geometry import Intrinsics
from stages.depth import run as depth_stage
from stages.depth import vit
from stages.depth.geometric import GeometricConfig, GeometricDepth, fill_holes, nanmedian_first_axis
from stages.depth.run import CARRY_CANDIDATES, FRAME_DATASETS, DepthConfig, run
from stages.evaluate.depth import evaluate_depth, inverse_to_depth
from stages.synth.raycast import Renderer
from stages.synth.scenes import build_scene
from stages.synth.trajectory import _look_at
from tests.conftest import write_images
from tests.depth.test_vit import TINY_DA2

runner = CliRunner()


def abs_rel(frames, inv_depths, scene):
    gt = load_ground_truth(scene)
    preds = [inverse_to_depth(inv, (frames.height, frames.width)) for inv in inv_depths]
    return evaluate_depth("x", frames.names, preds, [gt.depth_m(k) for k in range(len(frames))], "median").mean(
        "abs_rel"
    )


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_fusions_median_is_numpys_nanmedian(dtype):
    rng = np.random.default_rng(0)
    for views in range(1, 7):
        x = rng.normal(size=(views, 20, 30)).astype(dtype)
        x[rng.random(x.shape) < 0.5] = np.nan
        x[:, 0, 0] = np.nan  # a pixel no view sees
        with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
            expected = np.nanmedian(x, axis=0)
        got = nanmedian_first_axis(x)
        assert got.dtype == expected.dtype
        np.testing.assert_array_equal(got, expected)


def test_geometric_prior_beats_constant_depth(tiny_scene):
    frames = load_frames(tiny_scene)
    prior = GeometricDepth(frames)
    out = [prior.predict(k) for k in range(len(frames))]
    assert not any(low for _, _, low, _ in out)
    for inv, conf, _, _ in out:
        assert inv.shape == (72, 96) and np.isfinite(inv).all() and (inv >= 0).all()
        assert np.median(inv) == pytest.approx(1.0, rel=0.05) and 0 <= conf.min() and conf.max() <= 1
    ours = abs_rel(frames, [o[0] for o in out], tiny_scene)
    constant = abs_rel(frames, [np.ones((72, 96), np.float32)] * len(frames), tiny_scene)
    assert ours < 0.6 * constant, (ours, constant)


def test_multi_view_pose_refinement_sharpens_the_prior(tiny_scene):
    frames = load_frames(tiny_scene)
    scores = {}
    for rounds in (0, 5):
        prior = GeometricDepth(frames, GeometricConfig(pose_rounds=rounds))
        out = [prior.predict(k) for k in range(len(frames))]
        for inv, _, _, _ in out:
            assert np.isfinite(inv).all() and (inv >= 0).all() and np.median(inv) == pytest.approx(1.0, rel=0.05)
        scores[rounds] = abs_rel(frames, [o[0] for o in out], tiny_scene)
    assert scores[5] < scores[0], scores


def test_forward_walk_with_a_narrow_lens_gets_depth_from_low_parallax_views(tmp_path):
    """A 35 degree lens walking down a street: near pairs look like rotations and no searched pair reaches
    search_parallax_px, but pairs whose parallax stands well above their flow noise still triangulate."""
    from stages.synth.run import SynthConfig
    from stages.synth.run import run as synth

    scene = synth(
        SynthConfig(scene="outdoor", frames=40, width=96, height=72, distance=4.0, fov=35, workers=1, seed=0),
        tmp_path / "street",
    )
    frames, truth = load_frames(scene), load_ground_truth(scene)
    gt = truth.depth_m(int(truth.match(frames.names)[20]))
    results = {}
    for ratio in (GeometricConfig().noise_parallax_ratio, float("inf")):  # inf: the search's fixed threshold only
        results[ratio] = GeometricDepth(frames, GeometricConfig(noise_parallax_ratio=ratio)).predict(20)
    inv, conf, low, offset = results[GeometricConfig().noise_parallax_ratio]
    assert results[float("inf")][2] and not low and offset > GeometricConfig().max_offset
    good = (conf > 0.1) & (gt > 0)
    assert good.mean() > 0.3
    z, d = 1.0 / inv[good], gt[good]
    ours = np.mean(np.abs(z * np.median(d / z) - d) / d)
    constant = np.mean(np.abs(np.median(d) - d) / d)
    assert ours < 0.3 * constant, (ours, constant)


def _corridor_views(folder, moves):
    """Frames (96x72, 70 degree field of view) rendered from a point 3 m into the test corridor, one per move
    (sideways offset in m, yaw in degrees); returns the frames, their camera-to-world poses and depths."""
    import cv2

    scene = build_scene("corridor", np.random.default_rng(0))
    renderer = Renderer(scene)
    K = Intrinsics.from_fov(96, 72, 70)
    folder.mkdir()
    start = np.array([scene.path[0][0] + 3.0, scene.path[0][1], 1.5])
    poses, depths = [], []
    for k, (offset, yaw) in enumerate(moves):
        c2w = _look_at(start + [offset, 0.0, 0.0], np.deg2rad(yaw), 0.0, 0.0)
        rgb, depth = renderer.render(c2w, K, 96, 72)
        cv2.imwrite(str(folder / f"{k}.png"), rgb[..., ::-1])
        poses.append(c2w)
        depths.append(depth)
    return load_frames(folder, intrinsics=K), poses, depths


def test_pure_rotation_is_flagged_not_triangulated(tmp_path):
    frames, _, _ = _corridor_views(tmp_path / "spin", [(0.0, 4.0 * k) for k in range(5)])
    prior = GeometricDepth(frames)
    flags = [prior.predict(k) for k in range(5)]
    assert all(low for _, _, low, _ in flags)
    assert all(conf.max() == 0 for _, conf, _, _ in flags)


def test_frames_without_parallax_take_the_depth_of_the_last_measured_frame(tmp_path):
    """A sideways walk, then the camera turns in place: the turning frames have no parallax of their own, and
    carry the last measured frame's depth (lower confidence, named source) instead of a flat one."""
    moves = [(0.1 * k, 0.0) for k in range(4)] + [(0.3, 2.5 * k) for k in range(1, 6)]
    frames, _, depths = _corridor_views(tmp_path / "walk_then_turn", moves)
    geometric = GeometricConfig(search_offsets=())
    options = FrameOptions(intrinsics=tuple(frames.intrinsics.as_array()))
    outputs = {}
    for propagate in (True, False):
        spec = GeometricConfig(**{**geometric.__dict__, "propagate": propagate})
        config = DepthConfig(frames=options, geometric=spec)
        out = run(config, tmp_path / "walk_then_turn", tmp_path / f"depth_{propagate}.h5")
        with open_artifact(out, "depth") as (f, _):
            g = f["depth"]
            outputs[propagate] = {k: g[k][()] for k in ("inv_depth", "confidence", "low_parallax", "propagated_from")}
    carried, flat = outputs[True], outputs[False]
    low = np.flatnonzero(carried["low_parallax"])
    assert np.array_equal(low, np.flatnonzero(flat["low_parallax"])) and len(low) >= 2
    assert (flat["propagated_from"] == -1).all() and flat["confidence"][low].max() == 0
    sources, measured = carried["propagated_from"], np.flatnonzero(~carried["low_parallax"])
    assert (sources[measured] == -1).all()
    # Within reach (max_offset frames, without a search) of a recent measured frame a frame takes its depth from
    # one of them; beyond it, it stays flat.
    recent = {k: measured[measured < k][-CARRY_CANDIDATES:] for k in low}
    reached = [k for k in low if k - recent[k].max() <= geometric.max_offset]
    assert len(reached) >= 2
    assert all(sources[k] in recent[k] and k - sources[k] <= geometric.max_offset for k in reached)
    for k in set(low) - set(reached):
        assert sources[k] == -1 and carried["confidence"][k].max() == 0
    for k in reached:
        assert 0 < carried["confidence"][k].max() <= 0.5 * carried["confidence"][sources[k]].max() + 1e-3
    # Carried depth is about as good as its source's.
    quality = {
        name: abs_rel_of(carried["inv_depth"][ks], [depths[k] for k in ks])
        for name, ks in (("carried", reached), ("measured", measured))
    }
    assert quality["carried"] < max(1.5 * quality["measured"], 0.1), quality


def abs_rel_of(inv_depths, truths) -> float:
    """Mean Abs Rel of inverse depths against true z-depths, each frame scaled by its median ratio."""
    errors = []
    for inv, truth in zip(inv_depths, truths):
        seen = (truth > 0) & (inv > 1e-6)
        depth = 1.0 / inv[seen].astype(np.float64)
        depth *= np.median(truth[seen] / depth)
        errors.append(float(np.mean(np.abs(depth - truth[seen]) / truth[seen])))
    return float(np.mean(errors))


def test_fast_turn_flow_is_found_against_the_rotation_prewarp(tmp_path):
    """A walk that turns 14 degrees a frame: raw DIS loses its way, the rotation-prewarped flow does not."""
    from stages.common.geometry import invert_pose

    frames, poses, depths = _corridor_views(tmp_path / "turn", [(0.05 * k, 14.0 * k) for k in range(2)])
    K = frames.intrinsics
    prior = GeometricDepth(frames)
    assert prior._rotation_homography(0, 1) is not None
    # Ground-truth flow from the rendered depth and the poses.
    uv = prior._uv
    points = prior._rays * depths[0][..., None]
    T = invert_pose(poses[1]) @ poses[0]
    moved = points @ T[:3, :3].T + T[:3, 3]
    truth = (
        np.stack([K.fx * moved[..., 0] / moved[..., 2] + K.cx, K.fy * moved[..., 1] / moved[..., 2] + K.cy], -1) - uv
    )
    seen = (depths[0] > 0) & (prior.texture(0) > 0.1)
    raw = np.median(np.linalg.norm(prior._flow_of(prior._image(0), prior._image(1)) - truth, axis=-1)[seen])
    prewarped = np.median(np.linalg.norm(prior.flow(0, 1) - truth, axis=-1)[seen])
    assert prewarped < 0.5 and prewarped < 0.5 * raw, (prewarped, raw)


def test_fill_holes_interpolates():
    values = np.tile(np.linspace(1, 2, 16, dtype=np.float32), (16, 1))
    weights = np.ones_like(values)
    weights[4:12, 4:12] = 0
    filled = fill_holes(np.where(weights > 0, values, 0), weights)
    assert np.abs(filled - values).max() < 0.25 and np.isfinite(filled).all()


def test_artifact_no_op_resume_and_overwrite(tiny_scene, tmp_path, monkeypatch):
    out = tmp_path / "depth.h5"
    config = DepthConfig(frames=FrameOptions())
    reference = run(config, tiny_scene, tmp_path / "reference.h5")
    with open_artifact(reference, "depth") as (f, _):
        expected = f["depth/inv_depth"][()]
        assert f["depth/done"][()].all() and f["depth"].attrs["model"] == "geometric"
        assert f["depth/inv_depth"].chunks == (1, 72, 96) and f["depth/inv_depth"].compression == "gzip"

    calls = []
    original = GeometricDepth.predict

    def interrupted(self, k):
        if len(calls) == 5:
            raise KeyboardInterrupt
        calls.append(k)
        return original(self, k)

    monkeypatch.setattr(GeometricDepth, "predict", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(config, tiny_scene, out)
    assert not out.exists() and (tmp_path / "depth.h5.tmp").exists()
    monkeypatch.setattr(GeometricDepth, "predict", lambda self, k: calls.append(k) or original(self, k))
    calls.clear()
    run(config, tiny_scene, out)
    assert sorted(calls) == list(range(5, 12))  # only the frames the first run did not finish
    assert not (tmp_path / "depth.h5.tmp").exists()
    with open_artifact(out, "depth", frames=load_frames(tiny_scene)) as (f, _):
        resumed = f["depth/inv_depth"][()]
    # Frames 5.. were computed without the cached flows of frames 0..4; results agree to float16 precision.
    assert np.allclose(resumed[:5], expected[:5]) and np.allclose(resumed, expected, rtol=1e-2, atol=1e-2)

    calls.clear()
    before = out.stat().st_mtime_ns
    run(config, tiny_scene, out)
    assert calls == [] and out.stat().st_mtime_ns == before  # up to date: a no-op
    run(config, tiny_scene, out, overwrite=True)
    assert len(calls) == 12


def test_worker_processes_write_the_same_artifact_as_one_process(tiny_scene, tmp_path, monkeypatch):
    """Two processes share the frames out in runs of 3 consecutive frames (each run's edges recompute flows its
    neighbours also computed): every stored dataset is bit-identical to a single process's."""
    monkeypatch.setattr(depth_stage, "MIN_RUN_FRAMES", 2)
    calls = []
    original = GeometricDepth.predict
    monkeypatch.setattr(GeometricDepth, "predict", lambda self, k: calls.append(k) or original(self, k))
    stored = {}
    for workers in (1, 2):
        calls.clear()
        out = run(DepthConfig(frames=FrameOptions()), tiny_scene, tmp_path / f"workers{workers}.h5", workers=workers)
        # The spawned workers import the module afresh, without this test's spy: none of the calls are here.
        assert len(calls) == (12 if workers == 1 else 0)
        with open_artifact(out, "depth") as (f, _):
            stored[workers] = {name: f["depth"][name][()] for name in FRAME_DATASETS}
    for name in FRAME_DATASETS:
        assert np.array_equal(stored[1][name], stored[2][name]), name
    with pytest.raises(DpsrInputError, match="--workers"):
        run(DepthConfig(frames=FrameOptions()), tiny_scene, tmp_path / "refused.h5", workers=-1)


def test_network_model_through_the_stage(tiny_scene, tmp_path, monkeypatch):
    monkeypatch.setitem(vit.SPECS, "tiny-da2", TINY_DA2)
    weights = tmp_path / "tiny.pth"
    torch.manual_seed(0)
    model = vit.build_model(TINY_DA2)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    torch.save(model.state_dict(), weights)
    result = runner.invoke(
        app,
        [
            "-q",
            "depth",
            str(tiny_scene),
            "-o",
            str(tmp_path / "d.h5"),
            "--model",
            "tiny-da2",
            "--weights",
            str(weights),
            "--batch-size",
            "5",
            "--bf16",
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code == 0, result.output
    with open_artifact(tmp_path / "d.h5", "depth") as (f, header):
        inv = f["depth/inv_depth"][()]
        assert f["depth"].attrs["weights_sha256"] == header.inputs[0]["sha256"]
    assert inv.shape == (12, 72, 96) and np.isfinite(inv).all() and (inv >= 0).all()


def assert_input_error(result, fragment):
    assert result.exit_code == 2, result.output
    assert fragment in result.output and "Traceback" not in result.output


def test_bad_input(tiny_scene, tmp_path, monkeypatch):
    monkeypatch.delenv("DPSR_WEIGHTS_DIR", raising=False)
    out = str(tmp_path / "d.h5")
    assert_input_error(
        runner.invoke(app, ["depth", str(tiny_scene), "-o", out, "--model", "dpt-hybrid"]), "DPSR_WEIGHTS_DIR"
    )
    wrong = tmp_path / "dpt_hybrid-midas-501f0c75.pt"
    torch.save({"some.weight": torch.zeros(3)}, wrong)
    assert_input_error(
        runner.invoke(app, ["depth", str(tiny_scene), "-o", out, "--model", "dpt-hybrid", "--weights", str(wrong)]),
        "first missing key pretrained.model.cls_token",
    )
    monkeypatch.setenv("DPSR_WEIGHTS_DIR", str(tmp_path))
    assert_input_error(
        runner.invoke(app, ["depth", str(tiny_scene), "-o", out, "--model", "dpt-hybrid"]),
        "first unexpected key some.weight",
    )
    assert_input_error(
        runner.invoke(app, ["depth", str(tiny_scene), "-o", out, "--model", "midas-v9"]), "--model must be one of"
    )
    assert_input_error(
        runner.invoke(app, ["depth", str(tiny_scene), "-o", out, "--pose-rounds", "-1"]),
        "--pose-rounds must be 0 or more",
    )
    bare = tmp_path / "bare"
    write_images(bare, 3)
    uncalibrated = runner.invoke(app, ["depth", str(bare), "-o", out])
    assert_input_error(uncalibrated, "needs intrinsics")
    assert len(uncalibrated.output.strip().splitlines()) == 1, uncalibrated.output  # no warning of a guess before it
    single = tmp_path / "single"
    write_images(single, 1)
    assert_input_error(runner.invoke(app, ["depth", str(single), "-o", out, "--fov", "60"]), "at least 2 frames")
    assert not (tmp_path / "d.h5").exists() and not (tmp_path / "d.h5.tmp").exists()
