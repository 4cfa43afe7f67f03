"""Frame loading: intrinsics discovery, resizing, undistortion, video, and every bad input via the CLI."""

import hashlib
import json
import tracemalloc

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.datasets import write_intrinsics_json, write_transforms_json
from stages.common.errors import DpsrInputError
from stages.common.frames import load_frames, natural_key, parse_intrinsics
from stages.common.geometry import Calibration, Intrinsics
from tests.conftest import write_images

runner = CliRunner()


def cli(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def test_natural_sort_and_hashes(tmp_path):
    write_images(tmp_path, 12)
    frames = load_frames(tmp_path, fov=60)
    assert frames.names[:3] == ["frame0.png", "frame1.png", "frame2.png"] and frames.names[-1] == "frame11.png"
    assert sorted(["f10", "f9", "f1"], key=natural_key) == ["f1", "f9", "f10"]
    assert len(set(frames.hashes)) == 12
    assert frames.read(0).shape == (24, 32, 3) and frames.read(0).dtype == np.uint8


def test_intrinsics_priority_and_scaling(tmp_path):
    write_images(tmp_path / "f", 3, width=64, height=48)
    # Lowest priority first: the fov guess, scaled to the working size.
    frames = load_frames(tmp_path / "f", fov=90, size=(32, 24))
    assert np.allclose(frames.intrinsics.as_array(), [16.0, 16.0, 16.0, 12.0])
    write_transforms_json(
        tmp_path / "transforms.json", ["f/frame0.png"], np.eye(4)[None], Calibration(64, 48, Intrinsics(50, 51, 30, 20))
    )
    assert load_frames(tmp_path / "f").intrinsics_source.endswith("transforms.json")
    # intrinsics.json given at twice the image size is rescaled to the images first.
    write_intrinsics_json(tmp_path / "intrinsics.json", Calibration(128, 96, Intrinsics(100, 102, 64, 48)))
    frames = load_frames(tmp_path / "f", max_side=32)
    assert frames.intrinsics_source.endswith("intrinsics.json")
    assert (frames.width, frames.height) == (32, 24)
    assert np.allclose(frames.intrinsics.as_array(), [25.0, 25.5, 16.0, 12.0])
    frames = load_frames(tmp_path / "f", intrinsics=Intrinsics(*parse_intrinsics("40,41,32,24")), size=(32, 24))
    assert (
        np.allclose(frames.intrinsics.as_array(), [20.0, 20.5, 16.0, 12.0])
        and frames.intrinsics_source == "--intrinsics"
    )
    assert frames.read(1).shape == (24, 32, 3)


def test_distortion_is_undistorted_on_load(tmp_path):
    """Distort a sharp pattern with known coefficients; the loader must give back the pinhole image."""
    w, h = 160, 120
    K = Intrinsics(120.0, 120.0, 80.0, 60.0)
    dist = (0.2, -0.3, 0.001, -0.002, 0.1)
    v, u = np.indices((h, w)).astype(np.float32)
    pinhole = (np.sin(u / 3.0) * np.cos(v / 4.0) * 100 + 128).astype(np.float32)
    # For every distorted pixel, find where it comes from in the pinhole image (OpenCV: centres at integers).
    Kcv = K.matrix()
    Kcv[:2, 2] -= 0.5
    pts = np.stack([u.ravel(), v.ravel()], -1)[:, None, :]
    und = cv2.undistortPoints(pts, Kcv, np.array(dist), P=Kcv).reshape(h, w, 2)
    distorted = cv2.remap(pinhole, und[..., 0], und[..., 1], cv2.INTER_CUBIC)
    folder = tmp_path / "rgb"
    folder.mkdir()
    for k in range(2):
        cv2.imwrite(str(folder / f"{k}.png"), np.repeat(np.clip(distorted, 0, 255).astype(np.uint8)[..., None], 3, 2))
    calib = Calibration(w, h, K, dist)
    write_intrinsics_json(tmp_path / "intrinsics.json", calib)
    frames = load_frames(folder)
    assert frames.calibration.distortion == pytest.approx(dist)
    restored = frames.read(0)[..., 0].astype(np.float32)
    inner = (slice(20, h - 20), slice(25, w - 25))
    err = np.abs(restored - pinhole)[inner]
    raw_err = np.abs(distorted - pinhole)[inner]
    assert np.median(err) < 3.0 and np.median(err) < 0.2 * np.median(raw_err)


def _write_video(path, frames: int, width: int, height: int) -> list[np.ndarray]:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (width, height))
    rng = np.random.default_rng(0)
    for _ in range(frames):
        writer.write(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
    writer.release()
    capture, decoded = cv2.VideoCapture(str(path)), []
    while (frame := capture.read())[0]:
        decoded.append(frame[1])
    return decoded


def test_video_is_loaded(tmp_path):
    path = tmp_path / "clip.avi"
    decoded = _write_video(path, 6, 64, 48)
    frames = load_frames(path, fov=60, size=(32, 24))
    assert len(frames) == 6 and frames.names[0] == "clip_000000"
    assert np.allclose(frames.timestamps, np.arange(6) / 10)  # written at 10 frames a second
    assert frames.hashes == [hashlib.sha1(bgr.tobytes()).hexdigest() for bgr in decoded]
    for k, bgr in enumerate(decoded):
        expected = cv2.resize(bgr, (32, 24), interpolation=cv2.INTER_AREA)[..., ::-1]
        assert np.array_equal(frames.read(k), expected)


def test_video_is_shrunk_as_it_is_decoded(tmp_path):
    """A long video must not sit in memory at full size before it is brought to the working size."""
    path = tmp_path / "long.avi"
    _write_video(path, 60, 320, 240)
    full_size = 60 * 320 * 240 * 3
    tracemalloc.start()
    try:
        frames = load_frames(path, fov=60, size=(32, 24))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(frames) == 60
    assert peak < 0.35 * full_size, f"peak {peak / 1e6:.1f} MB for {full_size / 1e6:.1f} MB of decoded frames"


def test_hidden_files_are_skipped(tmp_path):
    write_images(tmp_path, 3)
    (tmp_path / "._frame0.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble resource fork")
    (tmp_path / ".thumb.jpg").write_bytes(b"not an image")
    frames = load_frames(tmp_path, fov=60)
    assert len(frames) == 3 and not any(name.startswith(".") for name in frames.names)


def test_subfolder_of_a_scene_is_found(tiny_scene):
    frames = load_frames(tiny_scene)
    assert frames.source.name == "images" and len(frames) == 12
    assert frames.intrinsics_source.endswith("intrinsics.json")
    assert np.allclose(frames.timestamps, np.arange(12) / 10)  # the scene's rgb.txt, not the names 000000 ...


# ------------------------------------------------------------------------- bad input, through the real CLI
def assert_input_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    for fragment in fragments:
        assert fragment in result.output, result.output


def test_missing_folder(tmp_path):
    assert_input_error(cli("info", tmp_path / "nope"), "does not exist")


def test_no_images(tmp_path):
    (tmp_path / "notes.txt").write_text("hi")
    assert_input_error(cli("info", tmp_path), "no images")


def test_one_frame_is_too_few(tmp_path):
    write_images(tmp_path, 1)
    assert_input_error(cli("info", tmp_path), "at least 2 frames")


def test_corrupt_image(tmp_path):
    write_images(tmp_path, 3)
    (tmp_path / "frame1.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    assert_input_error(cli("info", tmp_path), "cannot read image", "frame1.png")


def test_empty_image_file(tmp_path):
    write_images(tmp_path, 3)
    (tmp_path / "frame2.png").write_bytes(b"")
    assert_input_error(cli("info", tmp_path), "cannot read image", "frame2.png")


def test_mixed_resolutions(tmp_path):
    write_images(tmp_path, 2)
    cv2.imwrite(str(tmp_path / "frame2.png"), np.zeros((10, 10, 3), np.uint8))
    assert_input_error(cli("info", tmp_path), "mixed resolutions", "frame2.png is 10x10")


def test_bad_intrinsics_and_size_options(tmp_path):
    write_images(tmp_path, 2)
    assert_input_error(cli("info", tmp_path, "--intrinsics", "1,2,3"), "fx,fy,cx,cy")
    assert_input_error(cli("info", tmp_path, "--size", "big"), "320x240")
    assert_input_error(cli("info", tmp_path, "--fov", "200"), "--fov must be within (1, 179) degrees")


def test_not_a_video(tmp_path):
    path = tmp_path / "x.txt"
    path.write_text("x")
    assert_input_error(cli("info", path), "neither a folder of frames nor a video")


def test_ground_truth_that_matches_no_frame(tmp_path, tiny_scene):
    write_images(tmp_path / "other", 3)
    assert_input_error(
        cli("info", tmp_path / "other", "--fov", "60", "--gt", tiny_scene), "has no pose for any of the 3 frames"
    )


def test_ground_truth_that_matches(tiny_scene):
    result = cli("info", tiny_scene, "--gt", tiny_scene, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["ground_truth"]["matched"] == 12


def test_load_frames_raises_input_error_type(tmp_path):
    with pytest.raises(DpsrInputError):
        load_frames(tmp_path / "missing")


def test_a_truncated_video_loads_what_it_can_and_says_so(tmp_path, caplog):
    path = tmp_path / "clip.avi"
    _write_video(path, 30, 64, 48)
    data = path.read_bytes()
    truncated = tmp_path / "cut.avi"
    truncated.write_bytes(data[: len(data) // 2])
    with caplog.at_level("WARNING", logger="dpsr"):
        frames = load_frames(truncated, fov=60)
    assert 2 <= len(frames) < 25
    assert f"decoded {len(frames)} of the 30 frames cut.avi lists" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="dpsr"):
        assert len(load_frames(path, fov=60)) == 30
    assert "decoded" not in caplog.text
