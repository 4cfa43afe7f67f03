"""The synthetic scenes: layout, determinism, file formats, and that images, depth, poses and intrinsics agree."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.camera import backproject, in_front, project
from stages.common.datasets import load_ground_truth, read_intrinsics_json, read_transforms_json
from stages.common.frames import load_frames
from stages.common.geometry import invert_pose, pixel_centres, transform_points
from stages.synth.run import SynthConfig, run
from stages.synth.scenes import build_scene
from stages.synth.trajectory import path_length


@pytest.mark.parametrize("name", ["corridor", "rooms", "outdoor"])
def test_scenes_are_large_and_walkable(name):
    scene = build_scene(name, np.random.default_rng(1))
    assert path_length(scene) >= 100.0
    assert len(scene.walls) > 50 and len(scene.box_lo) > 5
    if name == "corridor":
        assert len(scene.doors) >= 3  # side rooms behind doors
        assert scene.walls.poster.max() >= 0


def test_outputs_read_back(tiny_scene):
    frames = load_frames(tiny_scene)
    gt = load_ground_truth(tiny_scene)
    assert gt.names == frames.names and len(gt) == 12
    tf = read_transforms_json(tiny_scene / "transforms.json")
    assert np.allclose(tf.c2w, gt.c2w, atol=1e-6)
    calib = read_intrinsics_json(tiny_scene / "intrinsics.json")
    assert (calib.width, calib.height) == (96, 72) and calib.intrinsics == frames.intrinsics
    depth = gt.depth_m(0)
    assert depth.shape == (72, 96) and depth.dtype == np.float32 and (depth > 0.1).all()
    meta = json.loads((tiny_scene / "scene.json").read_text())
    assert meta["walked_m"] == pytest.approx(3.0, rel=0.1)
    # Cameras stand upright at eye height in the z-up world, looking roughly horizontally.
    assert np.allclose(gt.c2w[:, 2, 3], 1.55, atol=0.05)
    assert (gt.c2w[:, :3, 1] @ [0, 0, 1] < -0.9).all()


def test_same_seed_same_scene(tmp_path):
    config = SynthConfig(scene="rooms", frames=3, width=40, height=30, distance=2.0, workers=1, seed=5)
    a, b = run(config, tmp_path / "a"), run(config, tmp_path / "b")
    for name in ("images/000002.png", "depth/000001.npy", "groundtruth.txt"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    c = run(SynthConfig(scene="rooms", frames=3, width=40, height=30, distance=2.0, workers=1, seed=6), tmp_path / "c")
    assert (a / "images/000000.png").read_bytes() != (c / "images/000000.png").read_bytes()


def test_parallel_rendering_matches_serial(tmp_path):
    base = dict(scene="outdoor", frames=4, width=40, height=30, distance=3.0, seed=2)
    serial = run(SynthConfig(**base, workers=1), tmp_path / "s")
    parallel = run(SynthConfig(**base, workers=2), tmp_path / "p")
    for k in range(4):
        assert (serial / f"images/{k:06d}.png").read_bytes() == (parallel / f"images/{k:06d}.png").read_bytes()


def test_outdoor_sky_has_invalid_depth(tmp_path):
    out = run(SynthConfig(scene="outdoor", frames=2, width=48, height=36, distance=1.0, workers=1), tmp_path / "o")
    depth = np.load(out / "depth/000000.npy")
    assert (depth == 0).any() and (depth > 0).any()
    assert (depth[0] == 0).sum() > (depth[-1] == 0).sum()  # sky at the top, street at the bottom


def test_reprojection_with_ground_truth_agrees(tiny_scene):
    """Warp frame k+2 into frame k with k's depth and the relative pose: colours must line up."""
    frames = load_frames(tiny_scene)
    gt = load_ground_truth(tiny_scene)
    K = frames.intrinsics
    uv = pixel_centres(frames.width, frames.height)
    warped_err, identity_err = [], []
    for k in range(0, 9, 3):
        a, b = frames.read_float(k), frames.read_float(k + 2)
        depth = gt.depth_m(k)
        points_a = backproject(uv, depth, K)
        b_from_a = invert_pose(gt.c2w[k + 2]) @ gt.c2w[k]
        uv_b, z_b = project(transform_points(b_from_a, points_a), K)
        inside = (
            in_front(z_b)
            & (uv_b[..., 0] > 1)
            & (uv_b[..., 0] < frames.width - 1)
            & (uv_b[..., 1] > 1)
            & (uv_b[..., 1] < frames.height - 1)
        )
        # Pixel centres sit at +0.5; cv2.remap samples at integer centres.
        map_xy = (np.nan_to_num(uv_b, nan=-10) - 0.5).astype(np.float32)
        warped = cv2.remap(b, map_xy[..., 0], map_xy[..., 1], cv2.INTER_LINEAR)
        warped_err.append(np.abs(warped - a).mean(-1)[inside])
        identity_err.append(np.abs(b - a).mean(-1)[inside])
    warped_med = np.median(np.concatenate(warped_err))
    identity_med = np.median(np.concatenate(identity_err))
    assert warped_med < 0.25 * identity_med, (warped_med, identity_med)
    assert warped_med < 0.02, warped_med


def test_cli_synth_and_bad_options(tmp_path):
    runner = CliRunner()
    out = tmp_path / "scene"
    result = runner.invoke(
        app, ["-q", "synth", str(out), "--frames", "2", "--size", "32x24", "--distance", "1", "--workers", "1"]
    )
    assert result.exit_code == 0, result.output
    assert str(out) in result.output and (out / "images/000001.png").exists()
    result = runner.invoke(app, ["synth", str(out), "--frames", "2"])
    assert result.exit_code == 2 and "not empty" in result.output
    result = runner.invoke(app, ["synth", str(tmp_path / "x"), "--scene", "moon"])
    assert result.exit_code == 2 and "--scene must be one of" in result.output
    result = runner.invoke(app, ["synth", str(tmp_path / "x"), "--frames", "1"])
    assert result.exit_code == 2 and "at least 2" in result.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.tmp").exists()


def test_a_walk_longer_than_the_layout_gets_a_longer_layout(tmp_path):
    """``--distance`` beyond the scene's own 120 m path lays out a longer one (it was silently cut to the path);
    with an explicit ``--length`` that is too short it is refused."""
    runner = CliRunner()
    out = tmp_path / "long"
    args = ["-q", "synth", str(out), "--frames", "41", "--size", "16x12", "--workers", "1", "--distance", "200"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    info = json.loads((out / "scene.json").read_text())
    assert info["walked_m"] == pytest.approx(200.0, rel=0.03) and info["path_length_m"] >= 201.0
    centres = load_ground_truth(out).c2w[:, :3, 3]
    assert np.linalg.norm(centres[-1, :2] - centres[0, :2]) > 20.0  # it walked on, past the default layout
    result = runner.invoke(app, ["synth", str(tmp_path / "x"), "--distance", "200", "--length", "100"])
    assert result.exit_code == 2 and "does not fit" in result.output
    assert not (tmp_path / "x").exists()
