"""dpsr view: the scene it builds (cameras, aligned ground truth) and the page a headless browser draws."""

import shutil
import socket
import subprocess
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from stages.common.geometry import quat_to_rotmat, se3_exp
from stages.common.posed import read_posed
from stages.render.view import ViewConfig, _wxyz, aligned_ground_truth, run


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_frustum_orientation_is_the_camera_to_world_rotation():
    R = se3_exp(np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6]))[:3, :3]
    w, x, y, z = _wxyz(R)
    assert np.allclose(quat_to_rotmat(np.array([x, y, z, w])), R, atol=1e-9)


def test_ground_truth_is_drawn_in_the_artifacts_frame(fit_scene, fixed_pose_fit):
    folder, _, _ = fit_scene
    posed = read_posed(fixed_pose_fit, None, need_frames=False)
    # The fixed-pose fit is posed by the ground truth itself: aligned, it lands on the fit's own centres.
    assert np.allclose(aligned_ground_truth(posed, folder), posed.c2w[:, :3, 3], atol=1e-6)
    # A scaled, moved copy of the ground truth aligns onto it all the same.
    moved = posed.c2w.copy()
    moved[:, :3, 3] = 2.5 * posed.c2w[:, :3, 3] + np.array([1.0, -2.0, 0.5])
    posed.c2w = moved
    assert np.allclose(aligned_ground_truth(posed, folder), moved[:, :3, 3], atol=1e-6)


@pytest.fixture()
def served(fixed_pose_fit):
    port = _free_port()
    config = ViewConfig(port=port, device="cpu", live_size=(32, 24))
    thread = threading.Thread(target=run, args=(config, fixed_pose_fit), kwargs={"serve_s": 60}, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            with urllib.request.urlopen(url, timeout=1) as page:
                return url, page.read().decode()
        except OSError:
            time.sleep(0.1)
    pytest.fail("dpsr view did not start serving")


def test_view_serves_the_viewer_page(served):
    _, page = served
    assert "<html" in page.lower() and "<script" in page.lower()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed")
def test_a_headless_browser_draws_the_scene(served, tmp_path):
    url, _ = served
    shot = tmp_path / "view.png"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
    command += ["--window-size=800,600", "--virtual-time-budget=20000", f"--screenshot={shot}", url]
    # The field's render arrives from the server in real time, which the browser's virtual clock does not wait
    # for: on a loaded machine the first page can be taken before it comes, so the page is loaded up to 3 times.
    for _ in range(3):
        subprocess.run(command, check=True, capture_output=True, timeout=120)
        image = cv2.imread(str(shot))
        assert image is not None and image.shape[:2] == (600, 800)
        if (image < 235).any(-1).mean() > 0.3:
            break
    # The viewer's empty canvas is white; the scene brings the field's render behind it and coloured frustums.
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    assert (image < 235).any(-1).mean() > 0.3
    assert ((hsv[..., 1] > 120) & (hsv[..., 2] > 80)).mean() > 0.002
