"""dpsr render: views of a fit through the real CLI, and its pieces (field blending, the smooth path, depth colours)."""

import json
import math

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import open_artifact
from stages.common.datasets import read_tum_trajectory, write_tum_trajectory
from stages.common.frames import FrameOptions
from stages.common.geometry import se3_exp
from stages.render.run import colour_depth, field_weights, smooth_path

runner = CliRunner()


def test_render_round_trips_and_evaluates(fit_scene, fixed_pose_fit, tmp_path):
    folder, _, _ = fit_scene
    fitted = fixed_pose_fit
    out = tmp_path / "renders"
    result = runner.invoke(
        app, ["-q", "render", str(fitted), "-o", str(out), "--video", str(tmp_path / "v.mp4"), "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    with open_artifact(out / "render.h5", "render") as (f, header):
        names = [n.decode() for n in f["render/names"][()]]
        rgb, depth = f["render/rgb"][()], f["render/depth"][()]
        assert f["render/acc"].shape == (2, 36, 48) and f["render/c2w"].shape == (2, 4, 4)
        assert depth.dtype == np.float16 and rgb.dtype == np.uint8
    assert header.inputs[0]["stage"] == "fit"
    assert len(names) == 2 and rgb.shape == (2, 36, 48, 3)
    png = cv2.imread(str(out / "rgb" / f"{names[0].rsplit('.', 1)[0]}.png"))[..., ::-1]
    assert np.array_equal(png, rgb[0])
    assert (out / "depth" / f"{names[1].rsplit('.', 1)[0]}.png").is_file()
    assert (tmp_path / "v.mp4").stat().st_size > 0
    report = tmp_path / "report"
    result = runner.invoke(
        app, ["-q", "evaluate", "--render", str(out / "render.h5"), "--gt", str(folder), "-o", str(report)]
    )
    assert result.exit_code == 0, result.output
    views = [m for m in json.loads((report / "metrics.json").read_text())["methods"] if "psnr" in m["results"]][0]
    frames = FrameOptions().load(folder)
    expected = np.mean(
        [
            -10 * math.log10(float(((rgb[k] / 255.0 - frames.read_float(frames.names.index(n))) ** 2).mean()))
            for k, n in enumerate(names)
        ]
    )
    assert views["results"]["psnr"] == pytest.approx(expected, abs=1e-3)

    # Footage without ground truth: the same views, scored against the frames alone.
    bare = ["-q", "evaluate", "--render", str(out / "render.h5"), "-o", str(tmp_path / "bare")]
    result = runner.invoke(app, bare)
    assert result.exit_code == 2 and "needs --frames" in result.output and not (tmp_path / "bare").exists()
    result = runner.invoke(app, [*bare, "--frames", str(folder)])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "bare" / "metrics.json").read_text())
    assert doc["ground_truth"] is None and [m["method_name"] for m in doc["methods"]] == [views["method_name"]]
    assert doc["methods"][0]["results"]["psnr"] == pytest.approx(expected, abs=1e-3)
    assert "Ground truth: none" in (tmp_path / "bare" / "report.md").read_text()


def test_render_of_arbitrary_poses_and_sizes(fixed_pose_fit, tmp_path):
    fitted = fixed_pose_fit
    with h5py.File(fitted) as f:
        c2w = f["poses/c2w"][()]
    path = tmp_path / "path.txt"
    write_tum_trajectory(path, np.arange(3) * 0.1, c2w[:3])
    out = tmp_path / "r"
    result = runner.invoke(
        app, ["-q", "render", str(fitted), "-o", str(out), "--poses", str(path), "--size", "24x18", "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    with h5py.File(out / "render.h5") as f:
        assert f["render/rgb"].shape == (3, 18, 24, 3)
        assert np.allclose(f["render/c2w"][()], read_tum_trajectory(path)[1])


def test_chunk_size_does_not_change_the_views(fixed_pose_fit, tmp_path):
    views = []
    for chunk in ("7", "100000"):
        out = tmp_path / f"chunk{chunk}"
        args = ["-q", "render", str(fixed_pose_fit), "-o", str(out), "--chunk", chunk, "--device", "cpu"]
        assert runner.invoke(app, args).exit_code == 0
        with h5py.File(out / "render.h5") as f:
            views.append((f["render/rgb"][()].astype(int), f["render/depth"][()].astype(np.float32)))
    assert np.abs(views[0][0] - views[1][0]).max() <= 1  # rounding to uint8 may differ by one level
    assert np.allclose(views[0][1], views[1][1], rtol=2e-3, atol=1e-3)


def test_smooth_path_video_has_a_view_per_camera(fixed_pose_fit, tmp_path):
    out, video = tmp_path / "path", tmp_path / "path.mp4"
    args = ["-q", "render", str(fixed_pose_fit), "-o", str(out), "--path", "smooth", "--video", str(video)]
    assert runner.invoke(app, [*args, "--size", "24x18", "--device", "cpu"]).exit_code == 0
    with h5py.File(out / "render.h5") as f:
        assert len(f["render/names"]) == 8 and f["render/rgb"].shape == (8, 18, 24, 3)
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 8


def test_video_is_h264_and_odd_sizes_are_padded(fixed_pose_fit, tmp_path):
    import imageio_ffmpeg

    video = tmp_path / "odd.mp4"
    args = ["-q", "render", str(fixed_pose_fit), "-o", str(tmp_path / "r"), "--frames", "all", "--size", "25x19"]
    assert runner.invoke(app, [*args, "--video", str(video), "--device", "cpu"]).exit_code == 0
    frames = imageio_ffmpeg.read_frames(str(video))
    meta = next(frames)
    assert meta["codec"].startswith("h264") and tuple(meta["size"]) == (26, 20)
    assert sum(1 for _ in frames) == 8 and not list(tmp_path.glob("*.tmp*"))


def test_one_field_renders_alone():
    assert field_weights(np.zeros((1, 3)), np.array([5.0, 0.0, 0.0])) == [(0, 1.0)]


def test_field_weights_blend_near_the_switch_and_sum_to_one():
    centres = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    assert field_weights(centres, np.array([0.1, 0.0, 0.0])) == [(0, 1.0)]  # deep in field 0: no blend
    half = dict(field_weights(centres, np.array([1.0, 0.0, 0.0])))
    assert half == {0: 0.5, 1: 0.5} or half == {1: 0.5, 0: 0.5}
    rng = np.random.default_rng(0)
    for position in rng.uniform(-1, 3, (200, 3)):
        weights = field_weights(centres, position)
        assert sum(w for _, w in weights) == pytest.approx(1.0) and all(w > 0 for _, w in weights)


def test_field_weights_change_continuously_along_a_path():
    centres = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    previous = None
    for x in np.linspace(0, 2, 401):
        weights = dict(field_weights(centres, np.array([x, 0.0, 0.0])))
        w1 = weights.get(1, 0.0)
        if previous is not None:
            assert abs(w1 - previous) < 0.05  # no jump when the nearest field changes
        previous = w1


def test_smooth_path_keeps_a_straight_walk_and_returns_rotations():
    n = 20
    c2w = np.repeat(np.eye(4)[None], n, 0)
    c2w[:, 0, 3] = np.arange(n) * 0.1
    rng = np.random.default_rng(1)
    noisy = c2w @ np.stack([se3_exp(np.r_[0, 0, 0, rng.normal(0, 0.01, 3)]) for _ in range(n)])
    views = smooth_path(noisy, sigma=3.0)
    assert views.names[0] == "path_00000" and len(views.names) == n
    rotations = views.c2w[:, :3, :3]
    assert np.allclose(rotations @ rotations.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    interior = slice(9, 11)  # away from the ends, a symmetric kernel keeps a constant-velocity position
    assert np.allclose(views.c2w[interior, :3, 3], c2w[interior, :3, 3], atol=1e-9)
    noise = np.abs(noisy[:, :3, :3] - np.eye(3)).mean()
    assert np.abs(rotations - np.eye(3)).mean() < 0.5 * noise  # the rotation jitter is smoothed


def test_colour_depth_is_turbo_of_inverse_depth():
    depth = np.tile(np.linspace(1.0, 10.0, 64), (8, 1))
    image = colour_depth(depth)
    assert image.shape == (8, 64, 3) and image.dtype == np.uint8
    turbo = cv2.applyColorMap(np.array([[255, 0]], np.uint8), cv2.COLORMAP_TURBO)[0]
    assert np.array_equal(image[0, 0], turbo[0]) and np.array_equal(image[0, -1], turbo[1])  # near: top of the map
    assert np.isfinite(colour_depth(np.full((4, 4), 3.0)).astype(float)).all()  # a flat map has no range
