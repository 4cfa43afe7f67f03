"""The frames a track or fit artifact posed, with the frames themselves, and a fit's scene as world points (its
refined depth, or its fields where they are dense).

Shared by the commands that hand a result on (``dpsr export``) or show it (``dpsr view``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .artifacts import open_artifact, read_array, read_header
from .camera import backproject
from .datasets import frame_timestamps
from .errors import DpsrInputError
from .frames import FrameOptions, FrameSet
from .geometry import Intrinsics

if TYPE_CHECKING:
    from .radiance.field import VMField

POINT_STRIDE = 2  # every second pixel of each refined depth map, each way
POINT_VOXEL = 0.005  # default voxel of the point filter, as a share of the median refined depth
FIELD_CELLS = 128  # cells per axis of the grid a field is sampled on, over its uncontracted cube
FIELD_MIN_ALPHA = 0.2  # default opacity across one cell above which a cell is a point of the surface


@dataclass
class Posed:
    """The frames an artifact posed: names, c2w, the held-out flags (a fit's), and the frames themselves."""

    names: list[str]
    c2w: np.ndarray
    test: np.ndarray
    frames: FrameSet
    index: np.ndarray  # each exported frame's index in ``frames``
    timestamps: np.ndarray  # seconds, as /frames/timestamps records them (older artifacts: from the names)
    intrinsics: Intrinsics  # the camera the poses were estimated with, at the size of ``frames``


def read_posed(
    artifact: Path, frames_path: Path | None, need_frames: bool, size: tuple[int, int] | None = None
) -> Posed:
    """The registered frames of a track or fit ``artifact``; with ``need_frames``, their images too (from
    ``frames_path``, else where the artifact says they came from, loaded as the artifact's stage loaded them, or
    at ``size``).

    The intrinsics are the artifact's own: a fit's, a track's (COLMAP refines an unknown focal length; FBA may
    take them from its depth prior), which need not be those the frames load with."""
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
        if size is not None:
            options["size"] = size
        frames = FrameOptions(**options).load(source)
    with open_artifact(artifact, header.stage, frames=frames) as (f, _):
        c2w = read_array(f, "poses/c2w")
        registered = read_array(f, "poses/registered").astype(bool) if "poses/registered" in f else None
        test = read_array(f, "fit/test").astype(bool) if "fit/test" in f else np.zeros(len(c2w), bool)
        own = next((key for key in ("fit/intrinsics", "track/intrinsics") if key in f), "frames/intrinsics")
        K = Intrinsics(*read_array(f, own).tolist())
        width, height = int(f["frames/intrinsics"].attrs["width"]), int(f["frames/intrinsics"].attrs["height"])
        timestamps = read_array(f, "frames/timestamps") if "frames/timestamps" in f else None  # older artifacts
    if frames is not None:
        K = K.scaled(frames.width / width, frames.height / height)
    if registered is None:
        registered = np.ones(len(c2w), bool)
    index = np.nonzero(registered)[0]
    if not len(index):
        raise DpsrInputError(f"{artifact.name} has no registered frame")
    names = [header.frame_names[i] for i in index]
    stamps = (timestamps if timestamps is not None else frame_timestamps(header.frame_names))[index]
    return Posed(names, c2w[index], test[index], frames, index, stamps, K)  # type: ignore[arg-type]


def aligned_ground_truth_poses(posed: Posed, gt: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """Ground-truth poses brought into ``posed``'s frame by the Sim(3) that maps their centres best onto its own.

    Returns:
        the aligned camera-to-world poses ``[M, 4, 4]`` of the matched frames, which of the posed frames matched
        (``[N]`` bool), and the alignment's scale (artifact units per ground-truth unit).
    """
    from evo.core.geometry import umeyama_alignment

    from .datasets import load_ground_truth

    truth = load_ground_truth(gt)
    idx = truth.match(posed.names)
    matched = idx >= 0
    if matched.sum() < 3:
        raise DpsrInputError(f"ground truth {gt} matches {int(matched.sum())} posed frames; aligning needs 3")
    aligned = truth.c2w[idx[matched]].copy()
    R, t, s = umeyama_alignment(aligned[:, :3, 3].T, posed.c2w[matched, :3, 3].T, True)
    aligned[:, :3, :3] = R @ aligned[:, :3, :3]
    aligned[:, :3, 3] = s * aligned[:, :3, 3] @ R.T + t
    return aligned, matched, float(s)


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
    if depth.shape[1:] != (posed.frames.height, posed.frames.width):
        raise ValueError("fused_points needs the frames at the fit's working size")
    K = posed.intrinsics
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
    fused, colour, cell = _voxel_means(xyz, rgb, POINT_VOXEL * median if voxel_px is None else voxel_px * median / K.fx)
    return FusedPoints(
        xyz=fused,
        rgb=np.round(colour).astype(np.uint8),
        sample_point=cell,
        sample_frame=np.concatenate(frames),
        sample_uv=np.concatenate(pixels),
    )


def has_refined_depth(artifact: Path) -> bool:
    """Whether ``artifact`` is a fit that holds refined depth (an incremental fit, not one on fixed poses)."""
    with open_artifact(artifact, read_header(artifact).stage) as (f, _):
        return "fit/refined_depth" in f


def field_points(
    artifact: Path, posed: Posed, cells: int = FIELD_CELLS, min_alpha: float = FIELD_MIN_ALPHA
) -> tuple[np.ndarray, np.ndarray]:
    """World points ``[P, 3]`` and uint8 colours where a fit's fields are dense.

    Each field is sampled at the centres of a ``cells``-cubed grid over its uncontracted cube (``|x|_inf <= 1``
    in field units, where it resolves surfaces; a contracted cell grows without bound and is always opaque); a
    cell whose opacity across its own side exceeds ``min_alpha`` is a point, coloured by the field as seen from
    the mean centre of the cameras it was trained with. Where fields overlap, points are averaged per cell.
    """
    from .radiance.field import VMField

    with open_artifact(artifact, "fit") as (f, _):
        if "fields" not in f or not len(f["fields"]):
            raise DpsrInputError(f"{artifact.name} holds no field")
        keys = sorted(f["fields"])
        fields = [VMField.read(f["fields"][key]) for key in keys]
        ranges = [np.asarray(f["fields"][key].attrs["frame_range"], np.int64) for key in keys]
    points, colours = [], []
    for field, (lo, hi) in zip(fields, ranges):
        seen = (posed.index >= lo) & (posed.index < hi) & ~posed.test
        if not seen.any():
            continue
        eye = (posed.c2w[seen, :3, 3].mean(0) - field.centre.numpy()) / field.radius
        x, rgb = dense_cells(field, eye, cells, min_alpha)
        points.append(field.centre.numpy() + field.radius * x)
        colours.append(rgb)
    if not points:
        raise DpsrInputError(f"no field of {artifact.name} was trained with a posed train frame")
    xyz, rgb = np.concatenate(points), np.concatenate(colours).astype(np.float64)
    if not len(xyz):
        raise DpsrInputError(
            f"no field of {artifact.name} has a cell with opacity above {min_alpha} (empty or undertrained fields; "
            "a lower --min-alpha keeps fainter cells)"
        )
    fused, colour, _ = _voxel_means(xyz, rgb, 2.0 * min(field.radius for field in fields) / cells)
    return fused, np.round(np.clip(colour, 0, 1) * 255).astype(np.uint8)


def _voxel_means(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``[M, 3]`` and their colours averaged per voxel of side ``voxel``: the means ``[P, 3]`` of both,
    and the voxel ``[M]`` each point fell into."""
    _, cell, count = np.unique(np.floor(xyz / voxel).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
    cell = cell.ravel()
    fused, colour = np.zeros((len(count), 3)), np.zeros((len(count), 3))
    np.add.at(fused, cell, xyz)
    np.add.at(colour, cell, rgb)
    return fused / count[:, None], colour / count[:, None], cell


def dense_cells(field: VMField, eye: np.ndarray, cells: int, min_alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``[P, 3]`` (field units) of the cells of ``field``'s uncontracted cube whose opacity across their
    own side exceeds ``min_alpha``, and their colours ``[P, 3]`` in [0, 1] seen from ``eye`` (field units)."""
    import torch

    axis = (np.arange(cells) + 0.5) / cells * 2 - 1
    grid = torch.as_tensor(
        np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3), dtype=torch.float32
    )
    eye_t = torch.as_tensor(np.asarray(eye), dtype=torch.float32)
    centres, colours = [np.zeros((0, 3))], [np.zeros((0, 3))]
    with torch.no_grad():
        for x in torch.split(grid, 1 << 18):
            coords = field.grid_coords(x)
            sigma = torch.zeros(len(x))
            occupied = field.occupied(coords)
            if occupied.any():
                sigma[occupied] = field.density(coords[occupied])
            dense = (1 - torch.exp(-sigma * (2.0 / cells))) > min_alpha
            if dense.any():
                viewdirs = torch.nn.functional.normalize(x[dense] - eye_t, dim=-1)
                colours.append(field.radiance(coords[dense], viewdirs).numpy().astype(np.float64))
                centres.append(x[dense].numpy().astype(np.float64))
    return np.concatenate(centres), np.concatenate(colours)
