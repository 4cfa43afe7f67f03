"""Real hand-held motion: rotation without parallax, wide baselines, frame states, and the synthetic motions."""

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import LOST, ROTATION_ONLY, TRACKED, open_artifact
from stages.common.datasets import load_ground_truth
from stages.common.frames import load_frames
from stages.common.geometry import Intrinsics, invert_pose, motion
from stages.synth.raycast import Renderer
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.synth.scenes import build_scene, with_object
from stages.synth.trajectory import _look_at, angular_rates_deg, orbit
from stages.track.config import FBAConfig, WindowConfig
from stages.track.features import load_unet
from stages.track.tracker import Tracker

runner = CliRunner()
SIZE = (160, 120)


def _render(folder, scene, poses, fov=70.0):
    """Frames of ``scene`` from ``poses`` into ``folder``; returns the frame set and the true depths."""
    renderer = Renderer(scene)
    K = Intrinsics.from_fov(*SIZE, fov)
    folder.mkdir()
    depths = []
    for k, c2w in enumerate(poses):
        rgb, depth = renderer.render(c2w, K, *SIZE)
        cv2.imwrite(str(folder / f"{k}.png"), rgb[..., ::-1])
        depths.append(depth)
    return load_frames(folder, intrinsics=K), np.stack(depths)


def _rotation_error_deg(T: np.ndarray, truth: np.ndarray) -> float:
    return motion(_rotation(T) @ invert_pose(_rotation(truth)))[1]


def _rotation(T: np.ndarray) -> np.ndarray:
    R = np.eye(4)
    R[:3, :3] = T[:3, :3]
    return R


def test_a_pure_rotation_is_solved_without_depth(tmp_path):
    """Flat, zero-confidence depth (a camera turning in place has no parallax): the rotation alone is solved."""
    scene = build_scene("corridor", np.random.default_rng(0))
    start = np.array([scene.path[0][0] + 3.0, scene.path[0][1], 1.5])
    poses = [_look_at(start, 0.0, 0.0, 0.0), _look_at(start, np.radians(3.0), np.radians(-1.5), np.radians(1.0))]
    frames, _ = _render(tmp_path / "spin", scene, poses)
    flat = np.ones((2, SIZE[1], SIZE[0]), np.float32)
    result = Tracker(frames, flat, np.zeros_like(flat), load_unet(), FBAConfig(window=WindowConfig(keyframes=0))).run()
    assert result.state.tolist() == [TRACKED, ROTATION_ONLY]
    truth = invert_pose(poses[1]) @ poses[0]
    assert _rotation_error_deg(result.relative[1], truth) < 0.1


def test_an_orbit_pair_converges_from_the_feature_start(tmp_path):
    """Two views 12 degrees apart round an object at 1.5 m: the ORB start (PnP on the prior) is close, and the
    feature-metric solve from it converges to the true pose; the tracker gets there too."""
    rng = np.random.default_rng(1)
    scene = build_scene("rooms", rng)
    centre = scene.path[0]
    scene = with_object(scene, centre, 0.7, 1.0, 2.0, rng)
    poses = orbit(centre, 1.5, 0.5, 40, np.random.default_rng(3))
    steps = [motion(invert_pose(poses[k + 1]) @ poses[k])[1] for k in range(len(poses) - 1)]
    k = int(np.argmin(np.abs(np.array(steps) - 12.0)))
    frames, depths = _render(tmp_path / "orbit", scene, poses[k : k + 2])
    inv = 1.0 / np.maximum(depths, 1e-3)
    inv /= np.median(inv, axis=(1, 2), keepdims=True)
    tracker = Tracker(
        frames,
        inv.astype(np.float32),
        np.ones_like(inv, dtype=np.float32),
        load_unet(),
        FBAConfig(window=WindowConfig(keyframes=0)),
    )
    truth = invert_pose(poses[k + 1]) @ poses[k]
    anchor = tracker.anchor(0, 1.0, 0.0)
    start = tracker._feature_start(anchor, 1)
    assert start is not None and _rotation_error_deg(start, truth) < 5.0  # a start, inside the basin
    solved = tracker._align(anchor, 1, start, tracker.config.lm)
    assert tracker._good(solved) and _rotation_error_deg(solved.T.double().numpy(), truth) < 0.5
    result = tracker.run()
    assert result.state.tolist() == [TRACKED, TRACKED]
    assert _rotation_error_deg(result.relative[1], truth) < 0.5
    t, t_true = result.relative[1][:3, 3], truth[:3, 3]
    assert np.degrees(np.arccos(t @ t_true / np.linalg.norm(t) / np.linalg.norm(t_true))) < 5.0


def test_frame_states_are_written_and_a_blank_frame_is_lost(tiny_scene, tmp_path):
    """A blank frame in the middle of a walk is lost (unregistered, counted); the frames after it relocalise."""
    folder = tmp_path / "blank"
    (folder / "images").mkdir(parents=True)
    for path in sorted((tiny_scene / "images").iterdir()):
        image = cv2.imread(str(path))
        if path.stem == "000005":
            image[:] = 128
        cv2.imwrite(str(folder / "images" / path.name), image)
    (folder / "intrinsics.json").write_text((tiny_scene / "intrinsics.json").read_text())
    depth, track = tmp_path / "depth.h5", tmp_path / "track.h5"
    assert runner.invoke(app, ["-q", "depth", str(folder), "-o", str(depth)]).exit_code == 0
    result = runner.invoke(app, ["-q", "track", str(folder), "--depth", str(depth), "-o", str(track)])
    assert result.exit_code == 0, result.output
    with open_artifact(track, "track") as (f, _):
        state, registered = f["track/state"][()], f["poses/registered"][()]
        attrs = dict(f["track"].attrs)
    assert state[5] == LOST and not registered[5]
    assert (state[[0, 1, 2, 3, 4, 6, 7]] == TRACKED).all()
    assert np.array_equal(registered, state != LOST)
    assert attrs["n_lost"] == (state == LOST).sum() and attrs["n_tracked"] == (state == TRACKED).sum()
    assert attrs["n_rotation_only"] == (state == ROTATION_ONLY).sum() and attrs["n_registered"] == registered.sum()
    info = runner.invoke(app, ["info", str(track)])
    assert info.exit_code == 0 and "n_lost" in info.output


def test_a_static_camera_is_refused_not_invented(tmp_path):
    folder = tmp_path / "static"
    folder.mkdir()
    image = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (5, 5), 1.5)
    for k in range(6):
        cv2.imwrite(str(folder / f"{k}.png"), image)
    depth = tmp_path / "depth.h5"
    assert runner.invoke(app, ["-q", "depth", str(folder), "--fov", "60", "-o", str(depth)]).exit_code == 0
    result = runner.invoke(
        app, ["-q", "track", str(folder), "--fov", "60", "--depth", str(depth), "-o", str(tmp_path / "t.h5")]
    )
    assert result.exit_code == 2
    assert "did not move" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "t.h5").exists()


def test_a_camera_turning_in_place_gets_its_rotations_through_the_cli(tmp_path):
    """No frame has parallax: depth is flat, every frame after the first is rotation-only, rotations measured."""
    scene = build_scene("corridor", np.random.default_rng(0))
    start = np.array([scene.path[0][0] + 3.0, scene.path[0][1], 1.5])
    angles = [(np.radians(2.0 * k), np.radians(-0.8 * k), np.radians(0.5 * k)) for k in range(6)]
    poses = [_look_at(start, *a) for a in angles]
    frames, _ = _render(tmp_path / "spin", scene, poses)
    K = ",".join(f"{v:.6f}" for v in frames.intrinsics.as_array())
    depth, track = tmp_path / "depth.h5", tmp_path / "track.h5"
    common = ["--intrinsics", K, "--max-side", "0"]
    assert runner.invoke(app, ["-q", "depth", str(tmp_path / "spin"), *common, "-o", str(depth)]).exit_code == 0
    result = runner.invoke(app, ["track", str(tmp_path / "spin"), *common, "--depth", str(depth), "-o", str(track)])
    assert result.exit_code == 0, result.output
    assert "no frame translated observably" in result.output
    with open_artifact(track, "track") as (f, _):
        state, c2w = f["track/state"][()], f["poses/c2w"][()]
    assert state.tolist() == [TRACKED] + [ROTATION_ONLY] * 5
    for k in range(1, 6):
        truth = invert_pose(poses[k]) @ poses[0]
        assert _rotation_error_deg(invert_pose(c2w[k]) @ c2w[0], truth) < 0.3


@pytest.mark.parametrize("motion_name", ["handheld", "orbit"])
def test_synth_motions_have_their_stated_rates(tmp_path, motion_name):
    config = SynthConfig(
        scene="rooms", motion=motion_name, frames=45, width=32, height=24, supersample=1, workers=1, seed=2
    )
    folder = synth(config, tmp_path / motion_name)
    gt, scene = load_ground_truth(folder), json.loads((folder / "scene.json").read_text())
    rate_hz = 1.0 / np.median(np.diff(gt.timestamps))
    rates = angular_rates_deg(gt.c2w, rate_hz)
    centres = gt.c2w[:, :3, 3]
    if motion_name == "handheld":
        assert rate_hz == pytest.approx(30.0, rel=1e-3)
        assert rates.max() == pytest.approx(60.0, rel=0.02)  # bursts up to 60 degrees/s
        assert np.median(rates) > 10.0
        assert np.ptp(centres, axis=0).max() < 0.2  # a few centimetres of translation
    else:
        steps = rates / rate_hz
        assert steps.min() >= 4.0 and steps.max() <= 16.0  # 5-15 degrees a frame, with a little aim jitter
        radii = np.linalg.norm(centres[:, :2] - scene["orbit_centre_m"], axis=1)
        assert 0.9 <= radii.min() and radii.max() <= 3.2 and abs(np.median(radii) - scene["orbit_radius_m"]) < 0.1


def test_distance_is_only_for_walks(tmp_path):
    result = runner.invoke(app, ["synth", str(tmp_path / "x"), "--motion", "handheld", "--distance", "3"])
    assert result.exit_code == 2 and "--distance" in result.output
