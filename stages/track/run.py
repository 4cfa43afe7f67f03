"""``dpsr track``: camera poses for every frame, as a track artifact.

Methods: ``colmap`` (the pycolmap baseline). The track artifact layout (docs/artifacts.md) is shared by every
method, so evaluation and fitting read any of them the same way.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common.artifacts import create_artifact
from ..common.errors import DpsrInputError
from ..common.frames import FrameOptions

log = logging.getLogger("dpsr")

STAGE = "track"
SCHEMA_VERSION = 1
METHODS = ("colmap",)


@dataclass
class TrackConfig:
    """Options of ``dpsr track``.

    Attributes:
        method: ``colmap``.
        frames: how frames are loaded (working size, intrinsics).
        overlap: COLMAP sequential matching: each frame is matched with this many following frames.
        seed: random seed of the mapper.
        threads: CPU threads for COLMAP (-1 = all).
    """

    method: str = "colmap"
    frames: FrameOptions = field(default_factory=FrameOptions)
    overlap: int = 10
    seed: int = 0
    threads: int = -1


def run(config: TrackConfig, frames_path: Path, out: Path) -> Path:
    """Track the frames in ``frames_path`` and write ``out`` (a track artifact); return ``out``."""
    if config.method not in METHODS:
        raise DpsrInputError(f"--method must be one of {', '.join(METHODS)}, got {config.method!r}")
    if config.overlap < 1:
        raise DpsrInputError(f"--overlap must be at least 1, got {config.overlap}")
    frames = config.frames.load(frames_path)
    from .colmap import run_colmap

    known = frames.intrinsics_known
    start = time.perf_counter()
    result = run_colmap(frames, known_intrinsics=known, overlap=config.overlap, seed=config.seed, threads=config.threads)
    wall = time.perf_counter() - start
    n_reg = int(result.registered.sum())
    log.info("COLMAP registered %d of %d frames (%d models, %d points) in %.1f s", n_reg, len(frames), result.n_models, result.n_points3d, wall)
    out = Path(out)
    with create_artifact(out, STAGE, config, frames=frames, schema_version=SCHEMA_VERSION) as f:
        poses = f.create_group("poses")
        c2w = poses.create_dataset("c2w", data=result.c2w)
        c2w.attrs["convention"] = "camera-to-world, OpenCV camera axes (x right, y down, z forward)"
        c2w.attrs["units"] = "scene units (arbitrary scale for monocular methods)"
        c2w.attrs["unregistered"] = "identity; see /poses/registered"
        poses.create_dataset("registered", data=result.registered)
        track = f.create_group("track")
        track.attrs["method"] = config.method
        track.attrs["wall_s"] = wall
        track.attrs["n_registered"] = n_reg
        track.attrs["registered_share"] = n_reg / len(frames)
        track.attrs["intrinsics_known"] = known
        track.attrs["n_models"] = result.n_models
        track.attrs["n_points3d"] = result.n_points3d
        for key, value in result.timings.items():
            track.attrs[key] = value
        k = track.create_dataset("intrinsics", data=result.intrinsics.as_array())
        k.attrs["order"] = "fx fy cx cy"
        k.attrs["units"] = "pixels at the working resolution; as refined by COLMAP when not known"
        obs = track.create_dataset("num_observations", data=result.num_observations)
        obs.attrs["units"] = "2D features with a triangulated 3D point, per frame"
        track.create_dataset("log", data=result.log_text)
    out.with_name(out.name + ".colmap.log").write_text(result.log_text)
    return out
