"""dpsr track --method fba end to end, the shipped feature weights, and bad input."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import open_artifact
from stages.common.datasets import load_ground_truth, read_tum_trajectory
from stages.common.frames import GUESSED, FrameOptions, load_frames
from stages.common.geometry import so3_exp
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth_run
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.config import FBAConfig, LMConfig
from stages.track.features import DEFAULT_WEIGHTS, ImagePyramid, UNetFeatures, load_unet
from stages.track.tracker import motion_jumps
from stages.track.train import PairSource, TrainConfig, make_pair, success_rate
from tests.conftest import write_images

runner = CliRunner()


@pytest.fixture(scope="module")
def depth_of_tiny(tiny_scene, tmp_path_factory):
    return depth_run(DepthConfig(frames=FrameOptions()), tiny_scene, tmp_path_factory.mktemp("fba") / "depth.h5")


@pytest.mark.parametrize(
    "features, window, global_ba", [("image", 0, False), ("learned", 0, True), ("learned", 4, True)]
)
def test_track_runs_end_to_end(tiny_scene, depth_of_tiny, tmp_path, features, window, global_ba):
    out, tum = tmp_path / "track.h5", tmp_path / "traj.txt"
    result = runner.invoke(
        app,
        [
            "-q",
            "track",
            str(tiny_scene),
            "--depth",
            str(depth_of_tiny),
            "--features",
            features,
            "--window",
            str(window),
            "-o",
            str(out),
            "--export-tum",
            str(tum),
        ]
        + ([] if global_ba else ["--no-global-ba"]),
    )
    assert result.exit_code == 0, result.output
    with open_artifact(out, "track") as (f, header):
        c2w = f["poses/c2w"][()]
        assert f["track"].attrs["global_ba"] == global_ba
        if global_ba:
            assert f["track/fba_c2w"].shape == (12, 4, 4) and len(f["track/global_ba_observations"]) == 12
            assert f["track"].attrs["global_ba_error_after_px"] <= f["track"].attrs["global_ba_error_before_px"]
            assert 0 <= f["track"].attrs["global_ba_resected"] < 12
            assert 0 <= f["track"].attrs["global_ba_far_points"] <= f["track"].attrs["global_ba_points"]
            assert 0 <= f["track"].attrs["global_ba_weak_links"] < 12
            uncertainty = f["track/step_uncertainty"][()]
            assert uncertainty.shape == (12,) and np.isfinite(uncertainty).all() and (uncertainty >= 0).all()
            assert f["track"].attrs["n_translation_undetermined"] == int((uncertainty > 1).sum())
            relative = f["poses/relative"][()]
            np.testing.assert_allclose(relative[1:], np.linalg.inv(c2w[1:]) @ c2w[:-1], atol=1e-9)
        else:
            assert "fba_c2w" not in f["track"]
        for name in (
            "converged",
            "cost",
            "iterations",
            "inlier_ratio",
            "keyframe",
            "depth_scale",
            "depth_exponent",
            "prior_slope",
            "prior_carried",
        ):
            assert len(f["track"][name]) == 12
        exponent = f["track/depth_exponent"][()]
        assert np.all(exponent == 1.0) if window == 0 else np.all((exponent >= 0.5) & (exponent <= 2.0))
        assert f["track"].attrs["features"] == features
        assert (f["track"].attrs["weights_sha256"] != "") == (features == "learned")
    assert header.inputs[0]["stage"] == "depth"
    assert np.allclose(c2w[0], np.eye(4)) and np.isfinite(c2w).all()
    stamps, poses = read_tum_trajectory(tum)
    assert np.allclose(poses, c2w, atol=1e-6)
    report = tmp_path / "report"
    result = runner.invoke(app, ["-q", "evaluate", "--gt", str(tiny_scene), "--poses", str(out), "-o", str(report)])
    assert result.exit_code == 0, result.output
    # The trajectory file carries the scene's own timestamps (its rgb.txt, 10 Hz), so that evo, or evaluate
    # matching by timestamp, pairs every pose with its ground truth.
    assert np.allclose(stamps, load_ground_truth(tiny_scene).timestamps)
    result = runner.invoke(app, ["-q", "evaluate", "--gt", str(tiny_scene), "--poses", str(tum), "-o", str(report)])
    assert result.exit_code == 0, result.output
    by_file = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
    assert by_file["n_matched"] == 12


def test_depth_the_prior_carried_from_another_frame_is_not_tracked_on(tiny_scene, depth_of_tiny, tmp_path):
    """Frames whose depth is marked carried (``/depth/propagated_from``) are tracked as frames without depth: the
    track is the one of an artifact whose confidence there is zero."""
    import shutil

    import h5py

    carried, zeroed = tmp_path / "carried.h5", tmp_path / "zeroed.h5"
    for path in (carried, zeroed):
        shutil.copy(depth_of_tiny, path)
    with h5py.File(carried, "r+") as f:
        f["depth/propagated_from"][5:8] = 4
    with h5py.File(zeroed, "r+") as f:
        f["depth/confidence"][5:8] = 0
    poses = {}
    for name, depth in (("carried", carried), ("zeroed", zeroed), ("plain", depth_of_tiny)):
        out = tmp_path / f"track_{name}.h5"
        args = ["-q", "track", str(tiny_scene), "--depth", str(depth), "--no-global-ba", "-o", str(out)]
        assert runner.invoke(app, args).exit_code == 0
        with open_artifact(out, "track") as (f, _):
            poses[name] = f["poses/c2w"][()]
    assert np.array_equal(poses["carried"], poses["zeroed"])
    assert not np.array_equal(poses["carried"], poses["plain"])


def test_a_jump_in_translation_or_rotation_is_flagged():
    config, recent = FBAConfig(), [(0.1, 1.0)] * 5
    steady = np.eye(4)
    steady[:3, :3], steady[:3, 3] = so3_exp(np.radians([0, 1.5, 0])), [0, 0, 0.12]
    assert not motion_jumps(steady, recent, 3.0, config)
    assert not motion_jumps(steady, [], 3.0, config)  # nothing to compare with yet
    turned = steady.copy()
    turned[:3, :3] = so3_exp(np.radians([0, 20, 0]))  # the translation is steady: only the rotation jumps
    assert motion_jumps(turned, recent, 3.0, config)
    leapt = steady.copy()
    leapt[:3, 3] = [0, 0, 0.5]
    assert motion_jumps(leapt, recent, 3.0, config)


def test_shipped_weights_load_and_are_small():
    model = load_unet()
    assert isinstance(model, UNetFeatures)
    assert DEFAULT_WEIGHTS.stat().st_size < 5e6
    levels = model(torch.rand(1, 3, 48, 64))
    assert [level.stride for level in levels] == [16, 4, 1]
    assert torch.allclose(levels[2].features.norm(dim=1), torch.ones(1, 48, 64), atol=1e-4)


def test_learned_features_converge_from_wider_perturbations(tmp_path):
    """On held-out synthetic pairs (a seed the weights never saw), the shipped features reach the true pose
    more often than the intensity pyramid from a wide start: up to 30 degrees and 40 % of the median depth,
    wider than the training range (12 degrees, 25 %)."""
    scene = synth(
        SynthConfig(scene="corridor", frames=40, width=160, height=120, distance=6.0, seed=777, workers=1),
        tmp_path / "heldout",
    )
    from stages.common.datasets import load_ground_truth
    from stages.common.frames import load_frames

    frames = load_frames(scene)
    gt = load_ground_truth(scene)
    source = PairSource(frames, gt.c2w, [gt.depth_m(k) for k in range(len(frames))])
    cfg = TrainConfig(max_rotation_deg=30.0, max_translation=0.4)
    rng = np.random.default_rng(123)
    pairs = [make_pair(source, rng, cfg) for _ in range(50)]
    lm = LMConfig()
    learned = success_rate(load_unet(), pairs, lm, (160, 120))
    image = success_rate(ImagePyramid(), pairs, lm, (160, 120))
    assert learned > image, (learned, image)


def assert_input_error(result, fragment):
    assert result.exit_code == 2, result.output
    assert fragment in result.output and "Traceback" not in result.output


def test_bad_input(tiny_scene, depth_of_tiny, tmp_path):
    out = str(tmp_path / "t.h5")
    assert_input_error(runner.invoke(app, ["track", str(tiny_scene), "-o", out]), "needs --depth")
    other = synth(SynthConfig(frames=3, width=96, height=72, distance=1.0, workers=1, seed=9), tmp_path / "other")
    assert_input_error(
        runner.invoke(app, ["track", str(other), "--depth", str(depth_of_tiny), "-o", out]),
        "was computed from 12 frames",
    )
    single = tmp_path / "single"
    write_images(single, 1)
    assert_input_error(
        runner.invoke(app, ["track", str(single), "--depth", str(depth_of_tiny), "-o", out]), "at least 2 frames"
    )
    assert_input_error(
        runner.invoke(app, ["track", str(tiny_scene), "--depth", str(depth_of_tiny), "--features", "sift", "-o", out]),
        "--features",
    )
    assert_input_error(
        runner.invoke(app, ["track", str(tiny_scene), "--depth", str(depth_of_tiny), "--window", "2", "-o", out]),
        "--window",
    )
    assert_input_error(
        runner.invoke(app, ["track", str(tiny_scene), "--depth", str(depth_of_tiny), "--shape-gate", "1.5", "-o", out]),
        "--shape-gate",
    )
    bad = tmp_path / "w.pt"
    bad.write_bytes(b"nope")
    assert_input_error(
        runner.invoke(app, ["track", str(tiny_scene), "--depth", str(depth_of_tiny), "--weights", str(bad), "-o", out]),
        "cannot read FBA feature weights",
    )
    assert not (tmp_path / "t.h5").exists()


def test_intrinsics_follow_the_depth_prior(tiny_scene, tmp_path):
    """Frames without a calibration take the intrinsics their prior was computed with; other ones are refused."""
    bare = tmp_path / "bare"
    shutil.copytree(tiny_scene / "images", bare)
    given = ",".join(f"{v:.6f}" for v in load_frames(tiny_scene).calibration.intrinsics.as_array())
    depth = tmp_path / "depth.h5"
    assert runner.invoke(app, ["-q", "depth", str(bare), "--intrinsics", given, "-o", str(depth)]).exit_code == 0
    taken_over, explicit = tmp_path / "taken_over.h5", tmp_path / "explicit.h5"
    track = ["-q", "track", str(bare), "--depth", str(depth), "--features", "image", "--no-global-ba"]
    assert runner.invoke(app, [*track, "-o", str(taken_over)]).exit_code == 0
    assert runner.invoke(app, [*track, "--intrinsics", given, "-o", str(explicit)]).exit_code == 0
    with open_artifact(taken_over, "track") as (f, _), open_artifact(explicit, "track") as (g, _):
        assert np.array_equal(f["poses/c2w"][()], g["poses/c2w"][()])
        assert np.array_equal(f["track/intrinsics"][()], g["track/intrinsics"][()])
        assert "recorded in depth.h5" in f["frames/intrinsics"].attrs["source"]
    assert_input_error(runner.invoke(app, [*track, "--fov", "30", "-o", str(tmp_path / "t.h5")]), "--fov 30")
    # A network prior may run on the default guess; that gives the tracker nothing to take over.
    with h5py.File(depth, "r+") as f:
        f["frames/intrinsics"].attrs["source"] = f"{GUESSED} of 60 degrees"
    assert_input_error(runner.invoke(app, [*track, "-o", str(tmp_path / "t.h5")]), "needs intrinsics")
