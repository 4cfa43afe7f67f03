"""Shared fixtures: every test makes its own data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.common import progress
from stages.synth.run import SynthConfig, run


def pytest_collection_modifyitems(config, items):
    """Tests marked ``cuda`` are skipped where torch sees no GPU."""
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _quiet_progress():
    progress.set_enabled(False)
    yield
    progress.set_enabled(True)


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A 12-frame, 96x72 corridor walk of 3 m with exact ground truth and no exposure drift."""
    out = tmp_path_factory.mktemp("synth") / "corridor"
    progress.set_enabled(False)
    return run(SynthConfig(frames=12, width=96, height=72, distance=3.0, exposure_drift=0.0, workers=1, seed=3), out)


def write_images(
    folder: Path, count: int, width: int = 32, height: int = 24, seed: int = 0, ext: str = ".png"
) -> list[Path]:
    """``count`` random RGB images named ``frame<k>`` (unpadded, to exercise natural sort)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for k in range(count):
        path = folder / f"frame{k}{ext}"
        cv2.imwrite(str(path), rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        paths.append(path)
    return paths


# dpsr fit on fixed poses, sized for tests: a few seconds on 2 cores, enough to beat the mean colour.
FIXED_POSE_FIT = ["--iters", "200", "--rays", "512", "--samples", "32", "--surface-samples", "8", "--final-res", "48"]
FIXED_POSE_FIT += ["--holdout", "4", "--device", "cpu"]


@pytest.fixture(scope="session")
def fit_scene(tmp_path_factory) -> tuple[Path, Path, Path]:
    """An 8-frame, 48x36 scene, its geometric depth artifact, and the folder holding both."""
    from stages.common.frames import FrameOptions
    from stages.depth.run import DepthConfig
    from stages.depth.run import run as depth_run

    root = tmp_path_factory.mktemp("fit")
    folder = run(
        SynthConfig(frames=8, width=48, height=36, distance=1.0, exposure_drift=0.0, workers=1, seed=5), root / "scene"
    )
    return folder, depth_run(DepthConfig(frames=FrameOptions()), folder, root / "depth.h5"), root


@pytest.fixture(scope="session")
def fixed_pose_fit(fit_scene) -> Path:
    """A fit artifact of ``fit_scene`` on its ground-truth poses (frames 0 and 4 held out), through the CLI."""
    from typer.testing import CliRunner

    from dpsr_cli.main import app

    folder, depth, root = fit_scene
    out = root / "fit.h5"
    args = ["-q", "fit", str(folder), "--poses", "gt", "--depth", str(depth), "-o", str(out), *FIXED_POSE_FIT]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return out
