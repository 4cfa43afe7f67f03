"""The frames a track or fit artifact posed, with the frames themselves, and a fit's refined depth as world points.

Shared by the commands that hand a result on (``dpsr export``) or show it (``dpsr view``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .artifacts import open_artifact, read_array, read_header
from .camera import backproject
from .datasets import frame_timestamps
from .errors import DpsrInputError
from .frames import FrameOptions, FrameSet

POINT_STRIDE = 2  # every second pixel of each refined depth map, each way
POINT_VOXEL = 0.005  # default voxel of the point filter, as a share of the median refined depth


@dataclass
class Posed:
    """The frames an artifact posed: names, c2w, the held-out flags (a fit's), and the frames themselves."""

    names: list[str]
    c2w: np.ndarray
    test: np.ndarray
    frames: FrameSet
    index: np.ndarray  # each exported frame's index in ``frames``
    timestamps: np.ndarray  # seconds (TUM names are timestamps; others are numbered at 10 Hz)


def read_posed(artifact: Path, frames_path: Path | None, need_frames: bool) -> Posed:
    """The registered frames of a track or fit ``artifact``; with ``need_frames``, their images too (from
    ``frames_path``, else where the artifact says they came from, loaded as the artifact's stage loaded them)."""
    header = read_header(artifact)
    if header.stage not in ("track", "fit"):
        raise DpsrInputError(f"{artifact.name} is a '{header.stage}' artifact; a track or a fit is needed")
    frames = None
    if need_frames:
        source = Path(frames_path or header.frames_source)
        if not source.exists():
            raise DpsrInputError(f"the frames of {artifact.name} ({source}) are not there; give them with --frames")
        options = dict(header.config.get("frames", {}))
        if options.get("size") is not None:
            options["size"] = tuple(options["size"])
        if options.get("intrinsics") is not None:
            options["intrinsics"] = tuple(options["intrinsics"])
        frames = FrameOptions(**options).load(source)
    with open_artifact(artifact, header.stage, frames=frames) as (f, _):
        c2w = read_array(f, "poses/c2w")
        registered = read_array(f, "poses/registered").astype(bool) if "poses/registered" in f else None
        test = read_array(f, "fit/test").astype(bool) if "fit/test" in f else np.zeros(len(c2w), bool)
    if registered is None:
        registered = np.ones(len(c2w), bool)
    index = np.nonzero(registered)[0]
    if not len(index):
        raise DpsrInputError(f"{artifact.name} has no registered frame")
    names = [header.frame_names[i] for i in index]
    stamps = frame_timestamps(header.frame_names)[index]
    return Posed(names, c2w[index], test[index], frames, index, stamps)  # type: ignore[arg-type]


@dataclass
class FusedPoints:
    """A fit's refined depth of its train frames, back-projected and averaged per voxel.

    Attributes:
        xyz: ``[P, 3]`` world points (voxel means), world units.
        rgb: ``[P, 3]`` uint8 colours (voxel means of the frames' pixels).
        sample_point: ``[M]`` the point each back-projected sample fell into.
        sample_frame: ``[M]`` the exported frame (index into ``Posed``) each sample came from.
        sample_uv: ``[M, 2]`` its pixel, centres at +0.5.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    sample_point: np.ndarray
    sample_frame: np.ndarray
    sample_uv: np.ndarray


def fused_points(artifact: Path, posed: Posed, voxel_px: float | None = None) -> FusedPoints:
    """World points and colours of every train frame's refined depth, averaged per voxel.

    Args:
        voxel_px: the voxel's side as the footprint of this many pixels at the median depth (so that the frames
            that see a surface meet in its voxels); default :data:`POINT_VOXEL` of the median depth.
    """
    with open_artifact(artifact, "fit") as (f, _):
        if "fit/refined_depth" not in f:
            raise DpsrInputError(f"{artifact.name} has no refined depth (a fit on fixed poses); --format ply needs one")
        depth = read_array(f, "fit/refined_depth")
    K = posed.frames.intrinsics
    rows, cols = np.mgrid[0 : posed.frames.height : POINT_STRIDE, 0 : posed.frames.width : POINT_STRIDE]
    uv = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1)
    points, colours, frames, pixels = [], [], [], []
    for k, i in enumerate(posed.index):
        if posed.test[k]:
            continue  # a held-out frame's depth is the field's guess at a view it was not trained on
        z = depth[i][rows, cols].astype(np.float64).ravel()
        keep = np.isfinite(z) & (z > 0)
        if not keep.any():
            continue
        camera = backproject(uv[keep], z[keep], K)
        points.append(camera @ posed.c2w[k][:3, :3].T + posed.c2w[k][:3, 3])
        colours.append(posed.frames.read(int(i))[rows, cols].reshape(-1, 3)[keep])
        frames.append(np.full(int(keep.sum()), k))
        pixels.append(uv[keep])
    if not points:
        raise DpsrInputError(f"{artifact.name} holds no refined depth of a train frame")
    xyz, rgb = np.concatenate(points), np.concatenate(colours).astype(np.float64)
    median = float(np.median(depth[depth > 0]))
    voxel = POINT_VOXEL * median if voxel_px is None else voxel_px * median / K.fx
    cells = np.floor(xyz / voxel).astype(np.int64)
    _, cell, count = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    cell = cell.ravel()
    fused = np.zeros((len(count), 3))
    np.add.at(fused, cell, xyz)
    colour = np.zeros((len(count), 3))
    np.add.at(colour, cell, rgb)
    return FusedPoints(
        xyz=fused / count[:, None],
        rgb=np.round(colour / count[:, None]).astype(np.uint8),
        sample_point=cell,
        sample_frame=np.concatenate(frames),
        sample_uv=np.concatenate(pixels),
    )


def has_refined_depth(artifact: Path) -> bool:
    """Whether ``artifact`` is a fit that holds refined depth (an incremental fit, not one on fixed poses)."""
    with open_artifact(artifact, read_header(artifact).stage) as (f, _):
        return "fit/refined_depth" in f
