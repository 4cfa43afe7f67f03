"""``dpsr export``: a track's or a fit's poses in the formats other tools read (COLMAP, nerfstudio, TUM), and
a fit's refined depth as a coloured point cloud (PLY).

The poses are the artifact's (a fit's refined ones); frames it did not register are left out. The COLMAP and
nerfstudio exports carry the frames as the stages saw them, undistorted, at the artifact's working resolution or
another (``--size``, ``--max-side``), in ``OUT/images/``, with the artifact's own pinhole intrinsics scaled to
them, so that they hold exactly for the images beside them.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..common import progress
from ..common.artifacts import reserved
from ..common.atomic import write_bytes_atomic
from ..common.datasets import write_transforms_json, write_tum_trajectory
from ..common.errors import DpsrInputError
from ..common.frames import working_size
from ..common.geometry import Calibration, c2w_to_cam_from_world
from ..common.posed import (
    FIELD_MIN_ALPHA,
    POINT_STRIDE,
    FusedPoints,
    Posed,
    field_points,
    fused_points,
    has_refined_depth,
    read_posed,
)

log = logging.getLogger("dpsr")

FORMATS = ("colmap", "nerfstudio", "tum", "ply")
PLY_SOURCES = ("depth", "field")
COLMAP_VOXEL_PX = 2.0 * POINT_STRIDE  # a COLMAP point's voxel, in pixels' footprints at the median depth
COLMAP_MAX_OBSERVATIONS = 2000  # points2D per image of a COLMAP export (a SIFT model has a few thousand)


@dataclass
class ExportConfig:
    """How ``dpsr export`` writes.

    Attributes:
        format: colmap (a sparse model and images/), nerfstudio (transforms.json and images/), tum (a file) or
            ply (a fit's points, coloured and voxel-filtered; a file).
        text: colmap: write the model as text (``cameras.txt`` ...) rather than binary.
        source: ply: ``depth`` (the fit's refined depth, back-projected) or ``field`` (its fields where dense).
        min_alpha: ply from the field: a grid cell (1/128 of a field's cube) is a point when its opacity across
            its own side exceeds this.
        size: colmap, nerfstudio: the images' size ``(W, H)``, the camera scaled to it; default the artifact's
            working size (a fit's is small: a splatting trainer wants the frames larger).
        max_side: colmap, nerfstudio: the images shrunk so the longer side is at most this (0: the original size).
    """

    format: str = "colmap"
    text: bool = False
    source: str = "depth"
    min_alpha: float = FIELD_MIN_ALPHA
    size: tuple[int, int] | None = None
    max_side: int | None = None


def run(config: ExportConfig, artifact: Path, out: Path, frames_path: Path | None = None) -> Path:
    """Export ``artifact`` (a track or a fit) as ``config.format`` into ``out``; return it.

    ``frames_path`` overrides where the artifact says its frames came from (needed for colmap and nerfstudio).
    """
    if config.format not in FORMATS:
        raise DpsrInputError(f"--format must be one of {', '.join(FORMATS)}, got {config.format!r}")
    out = Path(out)
    if config.format == "tum":
        if out.is_dir():
            raise DpsrInputError(f"{out} is a folder; --format tum writes a file, such as {out / 'poses.txt'}")
        with reserved(out, "poses.txt"):
            posed = read_posed(Path(artifact), frames_path, need_frames=False)
            write_tum_trajectory(out, posed.timestamps, posed.c2w)
        log.info("wrote %d poses to %s", len(posed.names), out)
        return out
    if config.source not in PLY_SOURCES:
        raise DpsrInputError(f"--source must be one of {', '.join(PLY_SOURCES)}, got {config.source!r}")
    if not 0 < config.min_alpha < 1:
        raise DpsrInputError(f"--min-alpha must be within (0, 1), got {config.min_alpha}")
    if config.format == "ply":
        if out.is_dir():
            raise DpsrInputError(f"{out} is a folder; --format ply writes a file, such as {out / 'points.ply'}")
        with reserved(out, "points.ply"):
            posed = read_posed(Path(artifact), frames_path, need_frames=True)
            if config.source == "field":
                xyz, rgb = field_points(Path(artifact), posed, min_alpha=config.min_alpha)
            else:
                points = fused_points(Path(artifact), posed)
                xyz, rgb = points.xyz, points.rgb
            write_ply(
                out, xyz, rgb, "refined depth of a fit" if config.source == "depth" else "dense cells of a fit's fields"
            )
        log.info("wrote %d points to %s", len(xyz), out)
        return out
    if out.exists() and not out.is_dir():
        raise DpsrInputError(f"-o {out} is a file; --format {config.format} writes a folder")
    if config.max_side is not None and config.max_side < 0:
        raise DpsrInputError(f"--max-side must be 0 (the original size) or more, got {config.max_side}")
    with reserved(out.with_name(out.name + ".export"), "export"):
        posed = read_posed(Path(artifact), frames_path, need_frames=True)
        frames = posed.frames
        if config.size is None and config.max_side is None:
            size = (frames.width, frames.height)
        else:
            original = (frames.calibration.width, frames.calibration.height)
            size = working_size(*original, config.size, config.max_side or None)
        # The points come from the artifact's own frames; the images and the camera may be larger.
        shown = posed if size == (frames.width, frames.height) else read_posed(Path(artifact), frames_path, True, size)
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            file_names = _write_images(tmp / "images", shown)
            points = None
            if has_refined_depth(Path(artifact)):
                points = fused_points(Path(artifact), posed, COLMAP_VOXEL_PX if config.format == "colmap" else None)
                scale = np.array([size[0] / frames.width, size[1] / frames.height])
                points = replace(points, sample_uv=points.sample_uv * scale)
            else:
                log.info("%s has no refined depth (a track, or a fit on fixed poses): no 3D points", artifact)
            if config.format == "colmap":
                _write_colmap(tmp / "sparse" / "0", shown, file_names, points, config.text)
            else:
                _write_nerfstudio(tmp, shown, file_names, points)
            if out.exists():
                shutil.rmtree(out)
            os.replace(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    log.info("wrote %d posed frames at %dx%d as %s to %s", len(posed.names), *size, config.format, out)
    return out


def _write_images(folder: Path, posed: Posed) -> list[str]:
    """The frames as the stages saw them (undistorted, working resolution) as PNGs; returns their file names."""
    folder.mkdir(parents=True)
    names = []
    for k, i in enumerate(progress.track(posed.index, "export images", total=len(posed.index))):
        name = f"{Path(posed.names[k]).stem}.png"
        cv2.imwrite(str(folder / name), posed.frames.read(int(i))[..., ::-1])
        names.append(name)
    return names


def _write_colmap(folder: Path, posed: Posed, file_names: list[str], points: FusedPoints | None, text: bool) -> None:
    """A COLMAP sparse model: one PINHOLE camera, an image per posed frame, and the fused points (if any), each
    observed where the frames' samples of its voxel lie; its statistics go to the log, as model_analyzer's."""
    import pycolmap

    folder.mkdir(parents=True)
    K = posed.intrinsics
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", K.fx, posed.frames.width, posed.frames.height)
    camera.params = [K.fx, K.fy, K.cx, K.cy]
    rec.add_camera_with_trivial_rig(camera)
    observations = _observations(points, len(file_names)) if points is not None else None
    for k, (name, c2w) in enumerate(zip(file_names, posed.c2w)):
        keypoints = pycolmap.Point2DList(
            [pycolmap.Point2D(xy) for xy in observations[k][0]] if observations is not None else []
        )
        image = pycolmap.Image(name=name, points2D=keypoints, camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(c2w_to_cam_from_world(c2w)))
    if points is not None and observations is not None:
        tracks: dict[int, list] = {}
        for k, (_, point_ids) in enumerate(observations):
            for idx, point in enumerate(point_ids.tolist()):
                tracks.setdefault(point, []).append(pycolmap.TrackElement(k + 1, idx))
        for point, elements in tracks.items():
            rec.add_point3D(points.xyz[point], pycolmap.Track(elements), points.rgb[point])
        rec.update_point_3d_errors()
    log.info(
        "COLMAP model: %d cameras, %d images (%d registered), %d points, %d observations, mean track length %.2f, "
        "mean observations per image %.1f, mean reprojection error %.3f px",
        rec.num_cameras(),
        rec.num_images(),
        rec.num_reg_images(),
        rec.num_points3D(),
        rec.compute_num_observations(),
        rec.compute_mean_track_length(),
        rec.compute_mean_observations_per_reg_image(),
        rec.compute_mean_reprojection_error(),
    )
    if text:
        rec.write_text(str(folder))
    else:
        rec.write(str(folder))


def _observations(points: FusedPoints, n_images: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per exported frame, its pixels ``[m, 2]`` and the points they observe ``[m]``: one sample per point and
    frame, at most :data:`COLMAP_MAX_OBSERVATIONS` per frame, spread evenly over its samples."""
    pair = points.sample_frame.astype(np.int64) * len(points.xyz) + points.sample_point
    _, first = np.unique(pair, return_index=True)
    first = np.sort(first)
    out = []
    for k in range(n_images):
        mine = first[points.sample_frame[first] == k]
        if len(mine) > COLMAP_MAX_OBSERVATIONS:
            mine = mine[np.linspace(0, len(mine) - 1, COLMAP_MAX_OBSERVATIONS).astype(np.int64)]
        out.append((points.sample_uv[mine].astype(np.float64), points.sample_point[mine]))
    return out


def _write_nerfstudio(folder: Path, posed: Posed, file_names: list[str], points: FusedPoints | None) -> None:
    """``transforms.json`` (OpenGL axes), with nerfstudio's train / test split for a fit's held-out frames, and
    the fused points as ``points.ply`` (its ``ply_file_path``)."""
    paths = [f"images/{name}" for name in file_names]
    calib = Calibration(posed.frames.width, posed.frames.height, posed.intrinsics, None)
    if points is not None:
        write_ply(folder / "points.ply", points.xyz, points.rgb)
    write_transforms_json(
        folder / "transforms.json",
        paths,
        posed.c2w,
        calib,
        posed.test if posed.test.any() else None,
        ply_file="points.ply" if points is not None else None,
    )


def write_ply(path: Path, points: np.ndarray, colours: np.ndarray, what: str = "depth of a fit") -> None:
    """A binary little-endian PLY of ``x y z`` (float32) and ``red green blue`` (uint8), written whole; ``what``
    goes into its comment line."""
    vertex = np.empty(
        len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    )
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["r"], vertex["g"], vertex["b"] = colours.T
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment dpsr export: {what}, world units\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    write_bytes_atomic(Path(path), header.encode() + vertex.tobytes())
