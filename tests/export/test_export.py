"""dpsr export through the real CLI, read back by the real readers: pycolmap, dpsr's transforms.json reader, evo."""

import json
import shutil

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.datasets import read_colmap_model, read_transforms_json, read_tum_trajectory
from stages.export.run import COLMAP_VOXEL_PX

runner = CliRunner()


def _export(artifact, out, *args):
    result = runner.invoke(app, ["-q", "export", str(artifact), "-o", str(out), *args])
    assert result.exit_code == 0, result.output
    return out


def _poses(artifact):
    with h5py.File(artifact) as f:
        return f["poses/c2w"][()], f["frames/intrinsics"][()], f["fit/test"][()] if "fit/test" in f else None


@pytest.fixture(scope="module")
def track(fit_scene, tmp_path_factory):
    folder, depth, _ = fit_scene
    out = tmp_path_factory.mktemp("export") / "track.h5"
    args = ["-q", "track", str(folder), "--depth", str(depth), "--features", "image", "--no-global-ba"]
    assert runner.invoke(app, [*args, "-o", str(out)]).exit_code == 0
    return out


def test_colmap_export_reads_back_through_pycolmap(fixed_pose_fit, tmp_path):
    out = _export(fixed_pose_fit, tmp_path / "colmap", "--format", "colmap")
    c2w, K, _ = _poses(fixed_pose_fit)
    model = read_colmap_model(out / "sparse" / "0")
    assert np.allclose(model.c2w, c2w, atol=1e-9)
    assert np.allclose(model.calibration.intrinsics.as_array(), K)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(rec.images) == 8 and len(rec.cameras) == 1
    image = cv2.imread(str(out / "images" / model.names[0]))
    assert image.shape[:2] == (model.calibration.height, model.calibration.width)  # the intrinsics' own size
    text = _export(fixed_pose_fit, tmp_path / "colmap_text", "--format", "colmap", "--text")
    assert (text / "sparse" / "0" / "cameras.txt").is_file()
    assert np.allclose(read_colmap_model(text / "sparse" / "0").c2w, c2w, atol=1e-6)


def test_nerfstudio_export_agrees_with_the_colmap_one_and_splits_held_out_frames(fixed_pose_fit, tmp_path):
    ns = _export(fixed_pose_fit, tmp_path / "ns", "--format", "nerfstudio")
    colmap = _export(fixed_pose_fit, tmp_path / "colmap", "--format", "colmap")
    from_ns, from_colmap = read_transforms_json(ns / "transforms.json"), read_colmap_model(colmap / "sparse" / "0")
    assert from_ns.names == from_colmap.names
    assert np.allclose(from_ns.c2w, from_colmap.c2w, atol=1e-6)
    assert np.allclose(from_ns.calibration.intrinsics.as_array(), from_colmap.calibration.intrinsics.as_array())
    data = json.loads((ns / "transforms.json").read_text())
    _, _, test = _poses(fixed_pose_fit)
    paths = [frame["file_path"] for frame in data["frames"]]
    assert data["test_filenames"] == [p for p, held in zip(paths, test) if held] and len(data["test_filenames"]) == 2
    assert sorted(data["train_filenames"] + data["test_filenames"]) == sorted(paths)
    assert all((ns / p).is_file() for p in paths)
    assert "ply_file_path" not in data  # a fit on fixed poses has no refined depth


def test_tum_export_of_a_track_reads_in_evo(track, tmp_path):
    from evo.tools import file_interface

    out = _export(track, tmp_path / "poses.txt", "--format", "tum")
    with h5py.File(track) as f:
        c2w, registered = f["poses/c2w"][()], f["poses/registered"][()].astype(bool)
    _, poses = read_tum_trajectory(out)
    assert np.allclose(poses, c2w[registered], atol=1e-8)
    trajectory = file_interface.read_tum_trajectory_file(str(out))
    assert trajectory.num_poses == registered.sum()
    assert np.allclose(trajectory.positions_xyz, c2w[registered][:, :3, 3], atol=1e-8)


@pytest.mark.parametrize(
    "case, fragment",
    [("depth", "'depth' artifact"), ("format", "--format"), ("tum-into-folder", "is a folder"), ("gone", "not there")],
)
def test_bad_exports_are_refused_with_one_line(fit_scene, fixed_pose_fit, tmp_path, case, fragment):
    _, depth, _ = fit_scene
    argv = {
        "depth": [str(depth), "-o", str(tmp_path / "x")],
        "format": [str(fixed_pose_fit), "--format", "ply", "-o", str(tmp_path / "x")],
        "tum-into-folder": [str(fixed_pose_fit), "--format", "tum", "-o", str(tmp_path)],
        "gone": [str(fixed_pose_fit), "--frames", str(tmp_path / "nowhere"), "-o", str(tmp_path / "x")],
    }[case]
    result = runner.invoke(app, ["-q", "export", *argv])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in result.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.tmp").exists()


TINY_INCREMENTAL = ["--init-iters", "4", "--iters-per-frame", "2", "--refine-iters", "2", "--rays", "128"]
TINY_INCREMENTAL += [
    "--samples",
    "8",
    "--surface-samples",
    "2",
    "--final-res",
    "16",
    "--holdout",
    "4",
    "--device",
    "cpu",
]


@pytest.fixture(scope="module")
def fit(fit_scene, track, tmp_path_factory):
    """An incremental fit: refined poses and refined depth."""
    folder, depth, _ = fit_scene
    out = tmp_path_factory.mktemp("export_fit") / "fit.h5"
    args = ["-q", "fit", str(folder), "--track", str(track), "--depth", str(depth), *TINY_INCREMENTAL, "-o", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    return out


def _read_ply(path):
    header, body = path.read_bytes().split(b"end_header\n", 1)
    lines = header.decode().splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    count = int(next(line for line in lines if line.startswith("element vertex")).split()[-1])
    assert len(body) == count * 15  # 3 float32 + 3 uint8 each
    return np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])


def test_colmap_export_of_a_fit_carries_its_points_observed_by_the_images(fit, tmp_path):
    out = _export(fit, tmp_path / "colmap", "--format", "colmap")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    c2w, _, test = _poses(fit)
    assert len(rec.images) == len(c2w) and rec.num_points3D() > 100
    assert rec.compute_mean_track_length() > 1.0  # a voxel seen by several frames is one point of several
    seen = set()
    for point_id, point in rec.points3D.items():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            assert image.points2D[element.point2D_idx].point3D_id == point_id
            seen.add(element.image_id)
    # Only train frames observe points (a held-out frame's depth is the field's guess), and every one does.
    assert seen == {image.image_id for image in rec.images.values() if not test[image.image_id - 1]}
    # Each observation lies within its voxel of where its point projects: the points are the frames' own depth.
    errors = [point.error for point in rec.points3D.values()]
    assert np.median(errors) < COLMAP_VOXEL_PX / 2
    ply = _read_ply(_export(fit, tmp_path / "points.ply", "--format", "ply"))
    assert rec.num_points3D() <= len(ply)


def test_nerfstudio_export_of_a_fit_points_to_its_ply(fit, tmp_path):
    out = _export(fit, tmp_path / "ns", "--format", "nerfstudio")
    data = json.loads((out / "transforms.json").read_text())
    assert data["ply_file_path"] == "points.ply"
    assert len(_read_ply(out / data["ply_file_path"])) > 100


def test_ply_of_a_fit_is_its_refined_depth_coloured_and_fused(fit, track, tmp_path):
    out = _export(fit, tmp_path / "points.ply", "--format", "ply")
    vertex = _read_ply(out)
    assert len(vertex) > 100
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
    with h5py.File(fit) as f:
        c2w, refined = f["poses/c2w"][()], f["fit/refined_depth"][()].astype(float)
    assert np.isfinite(xyz).all()
    # Points lie about as far from the cameras as the refined depth says.
    distance = np.linalg.norm(xyz[:, None] - c2w[None, :, :3, 3], axis=-1).min(1)
    assert 0.2 < np.median(distance) / np.median(refined[refined > 0]) < 2.0
    assert vertex["r"].std() > 0  # coloured from the frames, not a constant
    refused = runner.invoke(app, ["-q", "export", str(track), "--format", "ply", "-o", str(tmp_path / "t.ply")])
    assert refused.exit_code == 2 and "'track' artifact" in refused.stderr


def test_dense_cells_of_a_field_are_its_opaque_slab():
    import torch

    from stages.common.posed import dense_cells
    from stages.common.radiance.field import FieldConfig, VMField

    field = VMField(FieldConfig(), 32, np.zeros(3), 1.0, torch.Generator().manual_seed(0))
    with torch.no_grad():  # density: one rank, the (x, y) plane constant, its line along z peaked at z = 0.25
        field.density_planes.zero_()
        field.density_lines.zero_()
        field.density_planes[0, 0] = 1.0
        z_index = round((field.grid_coords(torch.tensor([[0.0, 0.0, 0.25]]))[0, 2].item() + 1) / 2 * 31)
        field.density_lines[0, 0, z_index, 0] = 20.0
    x, rgb = dense_cells(field, np.array([0.0, 0.0, -1.0]), cells=64, min_alpha=0.2)
    assert len(x) > 0.5 * 64 * 64 and np.isfinite(rgb).all() and ((rgb >= 0) & (rgb <= 1)).all()
    slab = (field.grid_coords(torch.tensor([[0.0, 0.0, 0.25]]))[0, 2].item(), 2.0 / 31)  # its centre and width
    z = field.grid_coords(torch.as_tensor(x, dtype=torch.float32))[:, 2].numpy()
    assert np.abs(z - slab[0]).max() < slab[1]  # every dense cell lies in the slab, and nothing else is dense
    assert np.ptp(x[:, 0]) > 1.8 and np.ptp(x[:, 1]) > 1.8  # the slab spans the cube


def test_ply_from_a_faint_field_is_refused_with_one_line(fixed_pose_fit, tmp_path):
    out = tmp_path / "field.ply"
    result = runner.invoke(
        app, ["-q", "export", str(fixed_pose_fit), "--format", "ply", "--source", "field", "-o", str(out)]
    )
    assert result.exit_code == 2 and "--min-alpha" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_export_at_another_size_scales_the_camera_and_the_observations(fit, tmp_path):
    native = pycolmap.Reconstruction(str(_export(fit, tmp_path / "native", "--format", "colmap") / "sparse" / "0"))
    large = _export(fit, tmp_path / "large", "--format", "colmap", "--size", "96x72")
    rec = pycolmap.Reconstruction(str(large / "sparse" / "0"))
    camera, small = rec.cameras[1], native.cameras[1]
    assert (camera.width, camera.height) == (96, 72) and (small.width, small.height) == (48, 36)
    assert np.allclose(camera.params, 2 * np.asarray(small.params))
    assert cv2.imread(str(large / "images" / rec.images[1].name)).shape == (72, 96, 3)
    # The same points, seen at twice the size: every observation twice as far from its projection.
    assert rec.num_points3D() == native.num_points3D()
    assert rec.compute_mean_reprojection_error() == pytest.approx(2 * native.compute_mean_reprojection_error())
    data = json.loads(
        (_export(fit, tmp_path / "ns", "--format", "nerfstudio", "--max-side", "0") / "transforms.json").read_text()
    )
    assert (data["w"], data["h"]) == (48, 36)  # the scene's own size


def test_export_carries_the_artifacts_camera_not_the_frames_guess(fit_scene, tmp_path):
    """A track of uncalibrated frames took its camera from the depth prior; the export must carry that one."""
    folder, _, _ = fit_scene
    bare = tmp_path / "bare"
    shutil.copytree(folder / "images", bare)
    depth, track = tmp_path / "depth.h5", tmp_path / "track.h5"
    assert runner.invoke(app, ["-q", "depth", str(bare), "--fov", "75", "-o", str(depth)]).exit_code == 0
    args = ["-q", "track", str(bare), "--depth", str(depth), "--features", "image", "--no-global-ba", "-o", str(track)]
    assert runner.invoke(app, args).exit_code == 0
    with h5py.File(track) as f:
        tracked = f["track/intrinsics"][()]
    rec = pycolmap.Reconstruction(str(_export(track, tmp_path / "colmap", "--format", "colmap") / "sparse" / "0"))
    assert np.allclose(rec.cameras[1].params, tracked)
    assert tracked[0] == pytest.approx(24 / np.tan(np.radians(37.5)))  # 75 degrees across 48 px, not the guess
