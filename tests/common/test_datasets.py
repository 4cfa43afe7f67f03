import cv2
import numpy as np
import pycolmap
import pytest

from stages.common.datasets import (
    TUM_DEPTH_FACTOR,
    load_ground_truth,
    read_colmap_model,
    read_transforms_json,
    read_tum_rgbd,
    write_intrinsics_json,
    write_transforms_json,
    write_tum_trajectory,
)
from stages.common.errors import DpsrInputError
from stages.common.geometry import Calibration, Intrinsics, c2w_to_cam_from_world
from tests.common.test_geometry import random_poses


def make_tum_folder(root, n=5):
    """A TUM RGB-D folder whose ground truth runs at 3x the frame rate with a small clock offset."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    stamps = 100.0 + np.arange(n) * 0.1
    gt_stamps = 99.9 + np.arange(3 * n + 6) / 30.0 + 0.003
    gt_poses = random_poses(len(gt_stamps), seed=7)
    write_tum_trajectory(root / "groundtruth.txt", gt_stamps, gt_poses)
    rgb_lines, depth_lines = ["# timestamp filename"], ["# timestamp filename"]
    for t in stamps:
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.zeros((8, 8, 3), np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t + 0.01:.6f}.png"), np.full((8, 8), 5000, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.01:.6f} depth/{t + 0.01:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    return stamps, gt_stamps, gt_poses


def test_tum_rgbd_association_and_depth_units(tmp_path):
    stamps, gt_stamps, gt_poses = make_tum_folder(tmp_path)
    gt = read_tum_rgbd(tmp_path)
    assert gt.names == [f"{t:.6f}.png" for t in stamps]
    for k, t in enumerate(stamps):
        nearest = int(np.argmin(np.abs(gt_stamps - t)))
        assert np.allclose(gt.c2w[k], gt_poses[nearest], atol=1e-7)
    assert gt.depth_m(0) == pytest.approx(np.full((8, 8), 5000 / TUM_DEPTH_FACTOR))
    # Through the dispatcher too, and matching by name.
    assert (load_ground_truth(tmp_path).match(gt.names[::-1]) == np.arange(5)[::-1]).all()


def test_depth_registered_to_distorted_images_is_undistorted_as_the_frames_are(tmp_path):
    """Kinect depth lines up with the raw (distorted) images; scored against undistorted frames, it must move too."""
    make_tum_folder(tmp_path, n=2)
    w, h = 80, 60
    K = Intrinsics(60.0, 60.0, 40.0, 30.0)
    dist = (0.25, -0.3, 0.001, -0.002, 0.1)
    v, u = np.indices((h, w)).astype(np.float32)
    pinhole = (1.0 + u / 40.0 + v / 60.0).astype(np.float32)  # metres, smooth: nearest sampling is exact enough
    Kcv = K.matrix()
    Kcv[:2, 2] -= 0.5
    pts = np.stack([u.ravel(), v.ravel()], -1)[:, None, :]
    und = cv2.undistortPoints(pts, Kcv, np.array(dist), P=Kcv).reshape(h, w, 2)
    distorted = cv2.remap(pinhole, und[..., 0], und[..., 1], cv2.INTER_LINEAR)
    for png in sorted((tmp_path / "depth").glob("*.png")):
        cv2.imwrite(str(png), np.round(distorted * TUM_DEPTH_FACTOR).astype(np.uint16))
    inner = (slice(3, h - 3), slice(3, w - 3))
    raw = load_ground_truth(tmp_path).depth_m(0)  # without a calibration it stays as recorded
    write_intrinsics_json(tmp_path / "intrinsics.json", Calibration(w, h, K, dist))
    restored = load_ground_truth(tmp_path).depth_m(0)
    valid = (restored > 0)[inner]
    raw_err, err = (np.abs(d - pinhole)[inner][valid] for d in (raw, restored))
    assert valid.mean() > 0.95 and raw_err.mean() > 0.01
    # Nearest-neighbour sampling leaves up to half a pixel of the ramp (1/40 + 1/60 m per pixel) in each pixel.
    assert err.mean() < 0.4 * raw_err.mean() and err.max() < 0.03


def test_plain_trajectory_matches_by_timestamp(tmp_path):
    stamps, *_ = make_tum_folder(tmp_path)
    gt = load_ground_truth(tmp_path / "groundtruth.txt")
    assert gt.names == []
    idx = gt.match([f"{t:.6f}.png" for t in stamps] + ["not_a_stamp.png"])
    assert (idx[:-1] >= 0).all() and idx[-1] == -1


def test_trajectory_errors(tmp_path):
    bad = tmp_path / "t.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(DpsrInputError, match="expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got '1 2 3'"):
        load_ground_truth(bad)
    bad.write_text("1 0 0 0 0 0 0 nan\n")
    with pytest.raises(DpsrInputError, match="qw is nan, not a finite number"):
        load_ground_truth(bad)
    with pytest.raises(DpsrInputError, match="does not exist"):
        load_ground_truth(tmp_path / "missing.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DpsrInputError, match="cannot tell what ground truth"):
        load_ground_truth(tmp_path / "empty")


def test_transforms_json_round_trip(tmp_path):
    poses = random_poses(6, seed=8)
    calib = Calibration(320, 240, Intrinsics(250, 251, 161, 119), (0.1, -0.05, 0.001, 0.002, 0.0))
    write_transforms_json(tmp_path / "transforms.json", [f"images/{k:03d}.png" for k in range(6)], poses, calib)
    gt = read_transforms_json(tmp_path / "transforms.json")
    assert gt.names == [f"{k:03d}.png" for k in range(6)]
    assert np.allclose(gt.c2w, poses)
    assert gt.calibration == calib


def test_colmap_model_round_trip_through_pycolmap(tmp_path):
    poses = random_poses(4, seed=9)
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 64, 48)
    camera.params = [100.0, 101.0, 32.5, 24.5]
    rec.add_camera_with_trivial_rig(camera)
    for k, c2w in enumerate(poses):
        image = pycolmap.Image(name=f"img{k}.png", camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(c2w_to_cam_from_world(c2w)))
    rec.write(str(tmp_path))
    gt = read_colmap_model(tmp_path)
    assert gt.names == [f"img{k}.png" for k in range(4)]
    assert np.allclose(gt.c2w, poses, atol=1e-9)
    assert gt.calibration.intrinsics == Intrinsics(100.0, 101.0, 32.5, 24.5)
    assert load_ground_truth(tmp_path).names == gt.names
