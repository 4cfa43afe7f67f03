"""Shared fixtures: every test makes its own data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.common import progress
from stages.synth.run import SynthConfig, run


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
