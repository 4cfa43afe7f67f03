"""report.html: one self-contained page with the tables and every plot, and (where Chromium is installed) that a
real browser draws it."""

import base64
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app

runner = CliRunner()


@pytest.fixture(scope="module")
def report(fit_scene, fixed_pose_fit, tmp_path_factory):
    folder, depth, _ = fit_scene
    root = tmp_path_factory.mktemp("html")
    rendered = root / "render"
    assert (
        runner.invoke(app, ["-q", "render", str(fixed_pose_fit), "--device", "cpu", "-o", str(rendered)]).exit_code == 0
    )
    args = ["-q", "evaluate", "--gt", str(folder), "--poses", str(fixed_pose_fit), "--depth", str(depth)]
    result = runner.invoke(app, [*args, "--render", str(rendered / "render.h5"), "-o", str(root / "report")])
    assert result.exit_code == 0, result.output
    return root / "report" / "report.html"


def test_report_html_holds_the_tables_and_every_plot_inline(report):
    page = report.read_text()
    assert page.startswith("<!doctype html>") and page.rstrip().endswith("</html>")
    for heading in ("Poses (sim3 alignment)", "Depth (median scaling)", "Views (held-out frames)"):
        assert f"<h2>{heading}</h2>" in page
    assert page.count("<table>") == 4  # poses, depth twice (median and sequence scaling), views
    # Self-contained: nothing is fetched from elsewhere.
    assert not re.search(r"(src|href)=['\"](?!data:)", page)
    images = re.findall(r"data:image/png;base64,([A-Za-z0-9+/=]+)", page)
    assert len(images) == 5  # trajectories, error over time, PSNR, depth maps, renders beside frames
    for encoded in images:
        image = cv2.imdecode(np.frombuffer(base64.b64decode(encoded), np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape[0] > 100 and image.std() > 5  # drawn, not blank


def test_report_html_shows_only_what_was_evaluated(fit_scene, tmp_path):
    folder, depth, _ = fit_scene
    result = runner.invoke(app, ["-q", "evaluate", "--gt", str(folder), "--depth", str(depth), "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "report.html").read_text()
    assert "Poses" not in page and page.count("data:image/png") == 1  # the depth maps alone


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed")
def test_report_html_renders_in_a_headless_browser(report, tmp_path):
    shot = tmp_path / "page.png"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}"]
    subprocess.run([*command, "--window-size=1200,6000", report.as_uri()], check=True, capture_output=True, timeout=120)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (6000, 1200)
    # Text and tables alone are grey; the plots' lines, depth maps and renders bring colour: they were drawn.
    saturated = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[..., 1] > 100
    assert (image < 240).any(-1).mean() > 0.02 and saturated.mean() > 0.01
