"""Readers that turn other stages' outputs into what the metrics take.

Each kind of input has one reader; a new stage's artifact (fit.h5 for poses, render.h5 for views) is
supported by adding a branch here, and nothing else changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.artifacts import open_artifact, read_array
from ..common.datasets import read_tum_trajectory
from ..common.errors import DpsrInputError

POSE_STAGES = ("track", "fit")


@dataclass
class EstimatedPoses:
    """Poses to evaluate. ``names`` is empty for a TUM file, which is matched by ``timestamps``."""

    method: str
    source: Path
    names: list[str]
    c2w: np.ndarray
    registered: np.ndarray
    timestamps: np.ndarray | None = None
    frames_source: str = ""
    wall_s: float | None = None


@dataclass
class DepthPrediction:
    """Inverse depth (relative) per frame, from a depth artifact."""

    method: str
    source: Path
    names: list[str]
    inv_depth: np.ndarray  # [N, H, W]


def read_poses(path: Path) -> EstimatedPoses:
    """Poses from a track artifact or a TUM trajectory file."""
    path = Path(path)
    if path.suffix != ".h5":
        stamps, c2w = read_tum_trajectory(path)
        return EstimatedPoses(path.stem, path, [], c2w, np.ones(len(c2w), bool), timestamps=stamps)
    with open_artifact(path, POSE_STAGES) as (f, header):
        c2w = read_array(f, "poses/c2w")
        registered = read_array(f, "poses/registered").astype(bool)
        group = f[header.stage] if header.stage in f else None
        method = (
            header.stage
            if group is None
            else f"{header.stage}:{group.attrs.get('method', group.attrs.get('mode', ''))}".rstrip(":")
        )
        wall = float(group.attrs["wall_s"]) if group is not None and "wall_s" in group.attrs else None
    if c2w.shape != (len(header.frame_names), 4, 4) or registered.shape != (len(header.frame_names),):
        raise DpsrInputError(f"{path.name}: /poses datasets do not match its {len(header.frame_names)} frames")
    return EstimatedPoses(
        method, path, header.frame_names, c2w, registered, frames_source=header.frames_source, wall_s=wall
    )


@dataclass
class RenderedViews:
    """Rendered images from a render artifact."""

    source: Path
    names: list[str]
    rgb: np.ndarray  # [N, H, W, 3] uint8
    selection: str
    sha1: list[str]  # content hash of the frame each view reproduces ("" for arbitrary poses)


def read_render(path: Path) -> RenderedViews:
    """Views from a render artifact (``/render/rgb`` and ``/render/names``)."""
    path = Path(path)
    with open_artifact(path, "render") as (f, _):
        rgb = read_array(f, "render/rgb")
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["render/names"][()]]
        selection = str(f["render"].attrs.get("selection", ""))
        sha1 = (
            [h.decode() if isinstance(h, bytes) else str(h) for h in f["render/sha1"][()]]
            if "render/sha1" in f
            else [""] * len(names)
        )
    if rgb.ndim != 4 or rgb.shape[0] != len(names) or rgb.shape[-1] != 3:
        raise DpsrInputError(f"{path.name}: /render/rgb has shape {rgb.shape}, expected [{len(names)}, H, W, 3]")
    return RenderedViews(path, names, rgb, selection, sha1)


def read_depth(path: Path) -> DepthPrediction:
    """Inverse depth from a depth artifact (``/depth/inv_depth``) or a fit artifact's ``/fit/refined_depth``."""
    path = Path(path)
    with open_artifact(path, ("depth", "fit")) as (f, header):
        if header.stage == "fit":
            if "fit/refined_depth" not in f:
                raise DpsrInputError(
                    f"{path.name} holds no refined depth (only an incremental fit, --track, stores it)"
                )
            z = read_array(f, "fit/refined_depth").astype(np.float32)
            inv = np.where(z > 0, 1.0 / np.maximum(z, 1e-9), 0.0).astype(np.float32)
            method = "fit refined"
        else:
            inv = read_array(f, "depth/inv_depth").astype(np.float32)
            method = str(f["depth"].attrs.get("model", "depth"))
    if inv.ndim != 3 or len(inv) != len(header.frame_names):
        raise DpsrInputError(f"{path.name}: depth has shape {inv.shape}, expected [{len(header.frame_names)}, H, W]")
    return DepthPrediction(method, path, header.frame_names, inv)
