"""Incremental joint learning: bound test, window overlap and release, flow / FBA losses, resume, end to end."""

import json

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.camera import backproject, project
from stages.common.geometry import Intrinsics, se3_exp
from stages.common.radiance.field import FieldConfig
from stages.common.radiance.volume import SamplingConfig
from stages.fit import incremental as incremental_module
from stages.fit.incremental import IncrementalConfig, IncrementalFit, LoopInputs
from stages.fit.losses import fba_consistency_loss, induced_flow_loss, normalised_depth_loss
from stages.fit.run import FitConfig
from stages.fit.trainer import DepthAlignment, FieldTrainingConfig
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth

runner = CliRunner()
TINY_FIT = [
    "--init-iters",
    "6",
    "--iters-per-frame",
    "3",
    "--refine-iters",
    "4",
    "--rays",
    "256",
    "--samples",
    "16",
    "--surface-samples",
    "4",
    "--final-res",
    "24",
    "--max-window",
    "6",
    "--overlap",
    "2",
    "--holdout",
    "5",
    "--device",
    "cpu",
]


def _walk(n: int, step: float) -> np.ndarray:
    """Relative motions of a camera walking forward ``step`` per frame."""
    relative = np.repeat(np.eye(4)[None], n, 0)
    relative[1:, 2, 3] = -step  # camera k-1 points seen from camera k, one step ahead
    return relative


def test_bound_test_opens_fields_with_overlapping_windows_and_releases_frames():
    n, w, h = 20, 24, 18
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8)
    spec = IncrementalConfig(
        init_frames=3,
        init_iters=1,
        iters_per_frame=1,
        refine_iters=1,
        max_drift=0.5,
        max_window=50,
        overlap=2,
        test_pose_iters=0,
        flow_pixels=32,
    )
    inputs = LoopInputs(
        n_frames=n,
        width=w,
        height=h,
        K=Intrinsics(20, 20, 12, 9),
        read_frame=images.__getitem__,
        prior=None,
        confidence=None,
        track_relative=_walk(n, 0.1),
        track_state=np.zeros(n, np.uint8),
        alignment=DepthAlignment(n, shift=False),
        test=np.zeros(n, bool),
        scene_depth=1.0,
    )
    config = FitConfig(
        incremental=spec,
        train=FieldTrainingConfig(rays=64, frames_per_batch=2, final_res=16, upsample_at=(), occupancy_at=()),
        sampling=SamplingConfig(strat=8, surface=0, bf16=False),
        field=FieldConfig(density_rank=2, app_rank=2, hidden=8),
        seed=0,
    )
    loop = IncrementalFit(inputs, config, "cpu")
    closed, held = [], []
    loop.run(on_close=lambda c, lp, tr: (closed.append(c), held.append(list(lp.store.indices))))
    assert len(closed) >= 3
    for before, after in zip(closed, closed[1:]):
        assert after.frames[:2] == before.frames[-2:]  # the new window keeps the last `overlap` frames
        assert after.next_window == [] or len(after.next_window) == 2
    # Each field closed when its newest camera was beyond max_drift (0.5 field units = 0.5 m here) of its centre.
    for c in closed[:-1]:
        centre_z = c.field.centre[2].item()
        assert abs(loop.poses.matrices_of([c.frames[-1]])[0][2, 3] - centre_z) > 0.5 - 1e-6
    # Memory: only the open window is held; released frames are gone, the last window stays.
    for c, frames_held in zip(closed, held):
        assert set(frames_held) <= set(c.frames)
    assert set(loop.store.indices) <= set(closed[-1].frames[-2:]) | set()
    assert loop.frozen.all() and loop.posed.all()


def test_flow_loss_is_zero_for_true_depth_and_pose_and_grows_with_pose_error():
    K = torch.tensor([60.0, 60.0, 32.0, 24.0])
    gen = torch.Generator().manual_seed(0)
    uv = torch.rand(400, 2, generator=gen) * torch.tensor([64.0, 48.0])
    depth = 2 + torch.rand(400, generator=gen) * 3
    a_to_b = torch.from_numpy(se3_exp(np.array([0.1, -0.05, 0.2, 0.01, 0.02, -0.01]))).float()
    points = (a_to_b[:3, :3] @ backproject(uv, depth, K).T).T + a_to_b[:3, 3]
    flow = project(points, K)[0] - uv
    valid = torch.ones(400, dtype=torch.bool)
    exact = induced_flow_loss(K, uv, depth, a_to_b.expand(400, 4, 4), flow, valid, 64.0)
    assert float(exact) < 1e-5
    losses = []
    for error in (0.002, 0.005, 0.01):
        wrong = torch.from_numpy(se3_exp(np.array([error, 0, 0, 0, error, 0]))).float() @ a_to_b
        losses.append(float(induced_flow_loss(K, uv, depth, wrong.expand(400, 4, 4), flow, valid, 64.0)))
    assert losses[0] > 1e-4 and losses == sorted(losses)


def test_depth_loss_forgives_the_prior_what_it_does_not_know_and_nothing_more():
    gen = torch.Generator().manual_seed(0)
    prior = 0.2 + torch.rand(3, 64, generator=gen)
    mask = torch.rand(3, 64, generator=gen) > 0.2
    scale = torch.tensor([[0.5], [2.0], [7.0]])
    for shift in (False, True):  # an unknown scale is free either way
        assert float(normalised_depth_loss(prior * scale, prior, mask, shift=shift)) < 1e-5
    shifted = prior * scale + 0.3
    assert float(normalised_depth_loss(shifted, prior, mask, shift=True)) < 1e-5
    # A prior known up to scale only (the geometric prior) holds the field to its shift.
    assert float(normalised_depth_loss(shifted, prior, mask, shift=False)) > 0.1
    # Both forms measure a change of shape in the same units: the deviation over the prior's spread.
    bent = prior * scale * (1 + 0.2 * torch.linspace(-1, 1, 64))
    ratio = normalised_depth_loss(bent, prior, mask, shift=False) / normalised_depth_loss(bent, prior, mask)
    assert 0.5 < float(ratio) < 2.0
    # Rows with too few confident rays are left out rather than normalised on noise.
    few = torch.zeros(3, 64, dtype=torch.bool)
    few[:, :4] = True
    assert float(normalised_depth_loss(shifted, prior, few, shift=False)) == 0.0


def test_fba_consistency_is_zero_for_agreeing_poses_and_grows_apart():
    K = torch.tensor([60.0, 60.0, 32.0, 24.0])
    points = torch.rand(2, 50, 3) + torch.tensor([0.0, 0.0, 2.0])
    tracked = torch.from_numpy(np.stack([se3_exp(np.array([0.1, 0, 0, 0, 0.01, 0]))] * 2)).float()
    assert float(fba_consistency_loss(K, points, tracked, tracked)) < 1e-8

    def moved(twist):
        return torch.from_numpy(se3_exp(np.array(twist))).float().expand(2, 4, 4) @ tracked

    apart = [float(fba_consistency_loss(K, points, moved([0, 0, 0, 0, e, 0]), tracked)) for e in (0.01, 0.05)]
    assert 0 < apart[0] < apart[1]
    # The paper's form: pixels, summed over a pair's points. 0.01 rad about y shifts every point by about
    # fx * 0.01 = 0.6 px (quadratic part of the Huber), 0.05 rad by about 3 px (linear part).
    assert 50 * 0.5 * 0.5**2 < apart[0] < 50 * 0.5 * 0.7**2
    assert 50 * 2.4 < apart[1] < 50 * 3.0


def test_fba_consistency_compares_only_rotations_of_rotation_only_pairs():
    K = torch.tensor([60.0, 60.0, 32.0, 24.0])
    points = torch.rand(2, 50, 3) + torch.tensor([0.0, 0.0, 2.0])
    tracked = torch.from_numpy(np.stack([se3_exp(np.array([0.1, 0, 0, 0, 0.01, 0]))] * 2)).float()
    shifted = tracked.clone()
    shifted[:, :3, 3] += torch.tensor([0.3, 0.0, 0.0])  # another translation, the same rotation
    rotation_only = torch.tensor([True, True])
    assert float(fba_consistency_loss(K, points, tracked, shifted)) > 100
    assert float(fba_consistency_loss(K, points, shifted, tracked, rotation_only)) < 1e-8
    turned = torch.from_numpy(se3_exp(np.array([0, 0, 0, 0, 0.02, 0]))).float().expand(2, 4, 4) @ tracked
    assert float(fba_consistency_loss(K, points, turned, tracked, rotation_only)) > 10


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """depth -> track through the CLI on a 16-frame, 48x36 walk of 3 m."""
    root = tmp_path_factory.mktemp("incremental")
    scene = synth(
        SynthConfig(frames=16, width=48, height=36, distance=3.0, exposure_drift=0.0, workers=1, seed=4), root / "scene"
    )
    for args in (
        ["depth", str(scene), "-o", str(root / "depth.h5")],
        ["track", str(scene), "--depth", str(root / "depth.h5"), "--features", "image", "-o", str(root / "track.h5")],
    ):
        result = runner.invoke(app, ["-q", *args])
        assert result.exit_code == 0, result.output
    return scene, root


def test_end_to_end_depth_track_fit_render_evaluate(pipeline, tmp_path):
    scene, root = pipeline
    out = tmp_path / "fit.h5"
    result = runner.invoke(
        app,
        [
            "-q",
            "fit",
            str(scene),
            "--track",
            str(root / "track.h5"),
            "--depth",
            str(root / "depth.h5"),
            "-o",
            str(out),
            *TINY_FIT,
        ],
    )
    assert result.exit_code == 0, result.output
    with h5py.File(out) as f:
        assert f.attrs["dpsr_stage"] == "fit" and f["fit"].attrs["mode"] == "incremental"
        n_fields = len(f["fields"])
        ranges = [tuple(f["fields"][k].attrs["frame_range"]) for k in sorted(f["fields"])]
        assert f["fit/refined_depth"].shape == (16, 36, 48) and (f["fit/refined_depth"][()] > 0).all()
        assert f["poses/registered"][()].all()
        c2w, view, test = f["poses/c2w"][()], f["fit/view_c2w"][()], f["fit/test"][()]
    with h5py.File(root / "track.h5") as t:
        relative = t["poses/relative"][()]
    assert n_fields >= 2 and ranges[0][0] == 0 and ranges[-1][1] == 16
    # A held-out frame's trajectory pose is the chain's from the refined train frame before it; the pose it is
    # rendered from was fitted to its field; a train frame is rendered from its trajectory pose.
    held_out = np.nonzero(test)[0][1:]
    assert len(held_out) == 3
    for k in held_out:
        assert np.abs(c2w[k] - c2w[k - 1] @ np.linalg.inv(relative[k])).max() < 1e-5
        assert np.abs(view[k] - c2w[k]).max() > 1e-5
    assert np.array_equal(view[~test], c2w[~test])
    renders = tmp_path / "renders"
    result = runner.invoke(app, ["-q", "render", str(out), "-o", str(renders), "--frames", "all", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    with h5py.File(renders / "render.h5") as r:
        assert np.allclose(r["render/c2w"][()], view)
    report = tmp_path / "report"
    result = runner.invoke(
        app,
        [
            "-q",
            "evaluate",
            "--gt",
            str(scene),
            "--poses",
            str(out),
            "--render",
            str(renders / "render.h5"),
            "--depth",
            str(root / "depth.h5"),
            "--depth",
            str(out),
            "-o",
            str(report),
        ],
    )
    assert result.exit_code == 0, result.output
    methods = json.loads((report / "metrics.json").read_text())["methods"]
    assert methods[0]["results"]["ate"] is not None and methods[-1]["results"]["psnr"] > 10
    prior, refined = (m for m in methods if m["method_name"].startswith("depth:"))
    assert refined["method_name"] == "depth: fit refined" and prior["inputs"]["depth"] != refined["inputs"]["depth"]


def _track_with_poses(pipeline, tmp_path, c2w):
    """A copy of the pipeline's track whose poses (and relative motions) are ``c2w``."""
    import shutil

    _, root = pipeline
    track = tmp_path / "track.h5"
    shutil.copy(root / "track.h5", track)
    with h5py.File(track, "r+") as f:
        f["poses/c2w"][...] = c2w
        f["poses/relative"][...] = np.stack([np.eye(4)] + [np.linalg.inv(c2w[k]) @ c2w[k - 1] for k in range(1, 16)])
    return track


def test_a_fit_from_exact_poses_keeps_them(pipeline, tmp_path):
    """Started from the true poses (brought into the track's units and gauge), the fit moves them by less than
    5 mm and 0.5 degree on average (measured: 2.3 mm and 0.29 degree of a 3 m walk; without L_FBA the poses drift
    by about 1.5 cm and 0.8 degree)."""
    from stages.common.posed import aligned_ground_truth_poses, read_posed

    scene, root = pipeline
    exact, _, s = aligned_ground_truth_poses(read_posed(root / "track.h5", None, need_frames=False), scene)
    exact = np.linalg.inv(exact[0]) @ exact  # the track's gauge: frame 0 at the origin
    out = tmp_path / "fit.h5"
    track = _track_with_poses(pipeline, tmp_path, exact)
    args = ["-q", "fit", str(scene), "--track", str(track), "--depth", str(root / "depth.h5"), *TINY_FIT]
    assert runner.invoke(app, [*args, "-o", str(out)]).exit_code == 0
    with h5py.File(out) as f:
        fitted = f["poses/c2w"][()]
    moved_m = np.linalg.norm(fitted[:, :3, 3] - exact[:, :3, 3], axis=1).mean() / s
    cos = (np.einsum("nij,nij->n", fitted[:, :3, :3], exact[:, :3, :3]) - 1) / 2
    moved_deg = np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()
    assert moved_m < 0.005 and moved_deg < 0.5, (moved_m, moved_deg)


def test_a_frame_the_track_lost_is_posed_by_the_fit_but_refused_as_a_fixed_pose(pipeline, tmp_path):
    import shutil

    from stages.common.artifacts import LOST

    scene, root = pipeline
    track = tmp_path / "track.h5"
    shutil.copy(root / "track.h5", track)
    with h5py.File(track, "r+") as f:  # frame 7 lost: unregistered, its pose the motion model's guess
        f["track/state"][7] = LOST
        f["poses/registered"][7] = False
        guess = f["poses/c2w"][6] @ np.linalg.inv(f["poses/c2w"][5]) @ f["poses/c2w"][6]
        f["poses/c2w"][7] = guess
    out = tmp_path / "fit.h5"
    args = ["-q", "fit", str(scene), "--track", str(track), "--depth", str(root / "depth.h5"), *TINY_FIT]
    result = runner.invoke(app, [*args, "-o", str(out)])
    assert result.exit_code == 0, result.output
    with h5py.File(out) as f:
        assert f["poses/registered"][()].all() and np.isfinite(f["poses/c2w"][()]).all()
    frozen = runner.invoke(app, [*args, "--freeze-poses", "-o", str(tmp_path / "frozen.h5")])
    assert frozen.exit_code == 2 and "no pose for 1 of 16 frames" in frozen.stderr


def test_resume_continues_from_the_last_closed_field_and_matches(pipeline, tmp_path, monkeypatch):
    scene, root = pipeline
    args = ["-q", "fit", str(scene), "--track", str(root / "track.h5"), "--depth", str(root / "depth.h5"), *TINY_FIT]
    full = tmp_path / "full.h5"
    assert runner.invoke(app, [*args, "-o", str(full)]).exit_code == 0
    part = tmp_path / "part.h5"
    opened = {"count": 0}
    original = IncrementalFit._open

    def interrupt_on_second_field(self, *a, **k):
        opened["count"] += 1
        if opened["count"] == 2:
            raise KeyboardInterrupt
        return original(self, *a, **k)

    monkeypatch.setattr(incremental_module.IncrementalFit, "_open", interrupt_on_second_field)
    result = runner.invoke(app, [*args, "-o", str(part)])
    assert result.exit_code == 130 and not part.exists()
    with h5py.File(part.with_name(part.name + ".tmp")) as f:
        assert list(f["fields"]) == ["000"]
    monkeypatch.setattr(incremental_module.IncrementalFit, "_open", original)
    result = runner.invoke(app, [*args, "-o", str(part), "--resume"])
    assert result.exit_code == 0, result.output
    with h5py.File(full) as a, h5py.File(part) as b:
        assert sorted(a["fields"]) == sorted(b["fields"])
        # Same seed, same state at the field boundary: the runs agree to float32 noise.
        assert np.abs(a["poses/c2w"][()] - b["poses/c2w"][()]).max() < 1e-4
        last = sorted(a["fields"])[-1]
        pa, pb = a[f"fields/{last}/params/density_planes"][()], b[f"fields/{last}/params/density_planes"][()]
        assert np.abs(pa - pb).max() < 1e-3


def test_bad_input_exits_2(pipeline, tmp_path):
    scene, root = pipeline
    other = synth(SynthConfig(frames=6, width=48, height=36, distance=1.0, workers=1, seed=8), tmp_path / "other")
    cases = [
        ["fit", str(scene), "-o", str(tmp_path / "a.h5")],  # neither --track nor --poses
        ["fit", str(scene), "--track", str(root / "track.h5"), "--poses", "gt", "-o", str(tmp_path / "b.h5")],
        ["fit", str(other), "--track", str(root / "track.h5"), "-o", str(tmp_path / "c.h5")],  # a track of other frames
        ["fit", str(scene), "--track", str(root / "depth.h5"), "-o", str(tmp_path / "d.h5")],  # not a track
    ]
    for args in cases:
        result = runner.invoke(app, ["-q", *args, *TINY_FIT])
        assert result.exit_code == 2, (args, result.output)
        assert result.output.strip().startswith("error:") and len(result.output.strip().splitlines()) == 1


def test_field_blending_ramps_to_half_at_the_switch_and_the_smooth_path_is_smooth():
    from stages.render.run import field_weights, smooth_path

    centres = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    assert field_weights(centres, np.array([0.2, 0, 0])) == [(0, 1.0)]
    mid = field_weights(centres, np.array([1.0, 0, 0]))
    assert [k for k, _ in mid] == [0, 1] or [k for k, _ in mid] == [1, 0]
    assert all(abs(w - 0.5) < 1e-9 for _, w in mid)
    left, right = field_weights(centres, np.array([0.999, 0, 0])), field_weights(centres, np.array([1.001, 0, 0]))
    assert abs(dict(left)[0] - dict(right)[0]) < 0.01  # continuous across the switch
    rng = np.random.default_rng(0)
    c2w = np.repeat(np.eye(4)[None], 40, 0)
    c2w[:, 0, 3] = np.arange(40) * 0.1 + rng.normal(0, 0.02, 40)
    views = smooth_path(c2w, 3.0)
    R = views.c2w[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.abs(np.diff(views.c2w[:, 0, 3], 2)).max() < np.abs(np.diff(c2w[:, 0, 3], 2)).max() / 3


def test_track_intrinsics_follow_the_fit_working_size(pipeline, tmp_path):
    scene, root = pipeline
    out = tmp_path / "small.h5"
    result = runner.invoke(
        app,
        [
            "-q",
            "fit",
            str(scene),
            "--poses",
            str(root / "track.h5"),
            "--depth",
            str(root / "depth.h5"),
            "--size",
            "24x18",
            "--iters",
            "2",
            "-o",
            str(out),
            *TINY_FIT,
        ],
    )
    assert result.exit_code == 0, result.output
    with h5py.File(root / "track.h5") as t, h5py.File(out) as f:
        assert np.allclose(f["fit/intrinsics"][()], t["track/intrinsics"][()] * 0.5)


def test_a_fit_frame_is_rendered_only_by_the_fields_trained_with_it():
    from stages.render.run import Scene

    test = np.zeros(20, bool)
    test[[0, 8, 10]] = True
    scene = Scene(
        fields=[None, None, None],
        sampling=None,
        intrinsics=None,
        width=8,
        height=6,
        names=[],
        c2w=np.zeros((20, 4, 4)),
        view_c2w=np.zeros((20, 4, 4)),
        test=test,
        sha1=[],
        ranges=np.array([[0, 10], [6, 15], [11, 20]]),
        appearance=None,
    )
    assert scene.candidates(3) == [0]
    assert scene.candidates(7) == [0, 1]  # a train frame in the overlap: either field, by distance
    assert scene.candidates(8) == [0]  # a held-out frame in the overlap: the field its pose was fitted to
    assert scene.candidates(16) == [2]
    assert scene.candidates(None) == [0, 1, 2]  # an arbitrary pose: every field


def test_presets_set_the_schedule_and_explicit_options_override_them(pipeline, tmp_path):
    from stages.common.errors import DpsrInputError
    from stages.fit.presets import fit_preset

    fast, default, quality = fit_preset("fast"), fit_preset("default"), fit_preset("quality")
    assert (
        fast.incremental.iters_per_frame
        < default.incremental.iters_per_frame
        < quality.incremental.iters_per_frame
        == 600
    )
    assert fast.train.rays < default.train.rays and (quality.train.start_res, quality.train.final_res) == (64, 640)
    with pytest.raises(DpsrInputError):
        fit_preset("slow")
    scene, root = pipeline
    out = tmp_path / "fast.h5"
    args = [
        "-q",
        "fit",
        str(scene),
        "--track",
        str(root / "track.h5"),
        "--depth",
        str(root / "depth.h5"),
        "--preset",
        "fast",
        "--iters-per-frame",
        "2",
        "--final-res",
        "24",
        "--max-window",
        "8",
        "--holdout",
        "5",
        "--device",
        "cpu",
        "--freeze-poses",
        "-o",
        str(out),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    with h5py.File(out) as f, h5py.File(root / "track.h5") as t:
        config = json.loads(f.attrs["config"])
        assert config["preset"] == "fast" and config["incremental"]["iters_per_frame"] == 2  # the option wins
        assert config["train"]["rays"] == fast.train.rays and config["incremental"]["refine_poses"] is False
        # Frozen poses: every train frame keeps the track's pose; held-out poses are fitted to their field.
        train = ~f["fit/test"][()].astype(bool)
        assert np.abs(f["poses/c2w"][()][train] - t["poses/c2w"][()][train]).max() < 1e-4
    result = runner.invoke(
        app,
        ["-q", "fit", str(scene), "--track", str(root / "track.h5"), "--preset", "slow", "-o", str(tmp_path / "x.h5")],
    )
    assert result.exit_code == 2 and "--preset must be one of" in result.output
