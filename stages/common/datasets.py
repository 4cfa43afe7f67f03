"""Readers and writers for the formats users bring: TUM RGB-D, TUM trajectories, transforms.json, COLMAP.

Every reader returns poses as c2w 4x4 in OpenCV axes (see :mod:`stages.common.geometry`) and raises
:class:`DpsrInputError` with a one-line message on anything it cannot use.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import write_text_atomic
from .errors import DpsrInputError
from .geometry import (
    Calibration,
    Intrinsics,
    cam_from_world_to_c2w,
    opencv_to_opengl,
    opengl_to_opencv,
    pose_from_tum,
    pose_to_tum,
)

TUM_DEPTH_FACTOR = 5000.0  # TUM RGB-D stores depth as uint16 PNG with 5000 units per metre
_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


@dataclass
class GroundTruth:
    """Known poses (and optionally depth) for a sequence, keyed by frame file name.

    Attributes:
        names: frame file names (basename), in sequence order; empty when the source only has timestamps.
        c2w: ``[N, 4, 4]`` camera-to-world poses, OpenCV axes.
        timestamps: ``[N]`` seconds, where the source has them.
        depth_paths: per frame, a depth file (``.png`` in TUM units, or ``.npy`` in metres), or ``None``.
        calibration: the camera, where the source describes it.
        source: where it was read from, for messages.
    """

    names: list[str]
    c2w: np.ndarray
    timestamps: np.ndarray | None = None
    depth_paths: list[Path | None] = field(default_factory=list)
    calibration: Calibration | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.c2w)

    def match(self, frame_names: list[str]) -> np.ndarray:
        """Index into this ground truth for each frame name (``-1`` where it has none).

        Frames are matched by file name; a source without names (a plain TUM trajectory) is matched by
        the nearest timestamp to frame names that are timestamps (``1311868169.163498.png``).

        Raises:
            DpsrInputError: when not a single frame matches.
        """
        if self.names:
            lookup = {n: i for i, n in enumerate(self.names)}
            lookup.update({Path(n).stem: i for i, n in enumerate(self.names)})
            idx = np.array([lookup.get(n, lookup.get(Path(n).stem, -1)) for n in frame_names])
        else:
            idx = _match_by_timestamp(self.timestamps, frame_names)
        if not (idx >= 0).any():
            raise DpsrInputError(
                f"ground truth {self.source} has no pose for any of the {len(frame_names)} frames "
                f"(first frame {frame_names[0]!r}; ground truth starts at {self._first_key()!r})"
            )
        return idx

    def _first_key(self) -> str:
        if self.names:
            return self.names[0]
        return f"t={self.timestamps[0]:.6f}" if self.timestamps is not None and len(self.timestamps) else "nothing"

    def depth_m(self, index: int) -> np.ndarray | None:
        """Ground-truth z-depth in metres for entry ``index``; 0 marks invalid pixels.

        A depth map registered to images with known distortion (TUM's Kinect depth) is undistorted as the
        frames are (nearest neighbour, so no depth is blended across an edge), to line up with the stages.
        """
        path = self.depth_paths[index] if index < len(self.depth_paths) else None
        if path is None:
            return None
        depth = read_depth_m(path)
        calib = self.calibration
        if calib is not None and calib.distortion is not None and depth.shape == (calib.height, calib.width):
            import cv2

            map_x, map_y = calib.undistortion_maps()
            depth = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderValue=0.0)
        return depth


def _match_by_timestamp(stamps: np.ndarray | None, frame_names: list[str], max_dt: float = 0.02) -> np.ndarray:
    if stamps is None or len(stamps) == 0:
        return np.full(len(frame_names), -1)
    frame_stamps = np.array([_stamp_or_nan(n) for n in frame_names])
    return np.where(
        np.isfinite(frame_stamps), associate_timestamps(np.nan_to_num(frame_stamps, nan=-1e18), stamps, max_dt), -1
    )


def _stamp_or_nan(name: str) -> float:
    try:
        return float(Path(name).stem)
    except ValueError:
        return math.nan


def read_depth_m(path: Path) -> np.ndarray:
    """Read a depth map in metres: ``.npy`` float metres, or a 16-bit PNG in TUM units (1/5000 m)."""
    import cv2

    path = Path(path)
    if path.suffix == ".npy":
        return np.load(path).astype(np.float32)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise DpsrInputError(f"cannot read {path} as a 16-bit depth PNG")
    return raw.astype(np.float32) / TUM_DEPTH_FACTOR


# ----------------------------------------------------------------------------------------------- intrinsics
def read_intrinsics_json(path: Path) -> Calibration:
    """Read dpsr's ``intrinsics.json``: ``width, height, fx, fy, cx, cy`` and optional ``k1 k2 p1 p2 k3``."""
    data = _load_json(path)
    values = {key: _number(path, data, key) for key in ("width", "height", "fx", "fy", "cx", "cy")}
    return checked_calibration(
        path,
        values["width"],
        values["height"],
        values["fx"],
        values["fy"],
        values["cx"],
        values["cy"],
        _distortion_from(data, path),
    )


def _number(path: Path, data: dict, key: str) -> float:
    if key not in data:
        raise DpsrInputError(f"{path}: field {key!r} is missing")
    try:
        return float(data[key])
    except (TypeError, ValueError):
        raise DpsrInputError(f"{path}: field {key!r} must be a number, got {data[key]!r}") from None


def checked_calibration(
    source: Path | str,
    width: float,
    height: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    distortion: tuple[float, float, float, float, float] | None = None,
) -> Calibration:
    """A :class:`Calibration` from a file's values, refusing (one line naming ``source`` and the field) a size
    or focal length that is not positive, and any value that is not finite."""
    for name, value in (("width", width), ("height", height), ("fx", fx), ("fy", fy)):
        if not (math.isfinite(value) and value > 0):
            raise DpsrInputError(f"{source}: {name} must be a positive number of pixels, got {value}")
    for name, value in (("cx", cx), ("cy", cy)):
        if not math.isfinite(value):
            raise DpsrInputError(f"{source}: {name} must be a finite number of pixels, got {value}")
    if width != int(width) or height != int(height):
        raise DpsrInputError(f"{source}: width and height must be whole pixels, got {width} x {height}")
    return Calibration(int(width), int(height), Intrinsics(fx, fy, cx, cy), distortion)


def write_intrinsics_json(path: Path, calib: Calibration) -> None:
    """Write ``intrinsics.json`` in the layout :func:`read_intrinsics_json` reads."""
    K = calib.intrinsics
    data: dict = {"model": "OPENCV" if calib.distortion else "PINHOLE", "width": calib.width, "height": calib.height}
    data.update(fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy)
    if calib.distortion:
        data.update(dict(zip(_DISTORTION_KEYS, calib.distortion)))
    Path(path).write_text(json.dumps(data, indent=1) + "\n")


def _distortion_from(data: dict, source: Path | str) -> tuple[float, float, float, float, float] | None:
    coeffs = tuple(_number(Path(source), data, k) if k in data else 0.0 for k in _DISTORTION_KEYS)
    for name, value in zip(_DISTORTION_KEYS, coeffs):
        if not math.isfinite(value):
            raise DpsrInputError(f"{source}: distortion {name} must be finite, got {value}")
    return coeffs if any(c != 0.0 for c in coeffs) else None  # type: ignore[return-value]


def _load_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DpsrInputError(f"cannot read {path} as JSON: {exc}") from None
    if not isinstance(data, dict):
        raise DpsrInputError(f"{path} must hold a JSON object")
    return data


# ---------------------------------------------------------------------------------------- TUM trajectories
_TUM_FIELDS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``timestamp tx ty tz qx qy qz qw`` lines (``#`` comments allowed).

    Returns:
        ``(timestamps [N], c2w [N, 4, 4])``.
    """
    path = Path(path)
    if not path.is_file():
        raise DpsrInputError(f"trajectory file {path} does not exist")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 8:
            raise DpsrInputError(
                f"{path}:{lineno}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {line[:60]!r}"
            )
        bad = [name for name, v in zip(_TUM_FIELDS, values) if not math.isfinite(v)]
        if bad:
            raise DpsrInputError(
                f"{path}:{lineno}: {bad[0]} is {values[_TUM_FIELDS.index(bad[0])]:g}, not a finite number"
            )
        rows.append(values)
    if not rows:
        raise DpsrInputError(f"trajectory file {path} holds no poses")
    arr = np.asarray(rows)
    return arr[:, 0], pose_from_tum(arr[:, 1:4], arr[:, 4:8])


def name_timestamps(names: list[str]) -> np.ndarray | None:
    """The frame names as seconds where every one is a number (TUM names its frames by their timestamps)."""
    try:
        return np.array([float(Path(n).stem) for n in names])
    except ValueError:
        return None


def frame_timestamps(names: list[str]) -> np.ndarray:
    """Frame names that are timestamps (TUM) keep them; others are numbered at 10 Hz."""
    stamps = name_timestamps(names)
    return stamps if stamps is not None else np.arange(len(names)) / 10.0


def listed_timestamps(folder: Path, names: list[str]) -> np.ndarray | None:
    """The timestamps an ``rgb.txt`` in or above ``folder`` (a TUM RGB-D or dpsr scene) lists for ``names``, or
    ``None`` when there is none or it does not list them all."""
    for listing in (folder / "rgb.txt", folder.parent / "rgb.txt"):
        if listing.is_file():
            stamps, files = _read_tum_list(listing)
            by_name = {Path(file).name: stamp for stamp, file in zip(stamps.tolist(), files)}
            if all(name in by_name for name in names):
                return np.array([by_name[name] for name in names])
    return None


def write_tum_trajectory(path: Path, timestamps: np.ndarray, c2w: np.ndarray) -> None:
    """Write c2w poses as a TUM trajectory, one ``timestamp tx ty tz qx qy qz qw`` line each."""
    rows = pose_to_tum(np.asarray(c2w))
    lines = ["# timestamp tx ty tz qx qy qz qw  (camera-to-world, OpenCV camera axes)"]
    lines += [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in row) for t, row in zip(timestamps, rows)]
    write_text_atomic(Path(path), "\n".join(lines) + "\n")


def _read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    stamps, files = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) < 2 or line.startswith("#"):
            continue
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise DpsrInputError(f"{path}: bad timestamp {parts[0]!r}") from None
        files.append(parts[1])
    return np.asarray(stamps), files


def associate_timestamps(a: np.ndarray, b: np.ndarray, max_dt: float) -> np.ndarray:
    """For each stamp in ``a`` the index of the nearest stamp in ``b`` within ``max_dt`` (else -1)."""
    if len(b) == 0:
        return np.full(len(a), -1)
    order = np.argsort(b)
    sb = b[order]
    j = np.clip(np.searchsorted(sb, a), 1, max(len(sb) - 1, 1))
    left = np.clip(j - 1, 0, len(sb) - 1)
    right = np.clip(j, 0, len(sb) - 1)
    pick = np.where(np.abs(sb[left] - a) <= np.abs(sb[right] - a), left, right)
    return np.where(np.abs(sb[pick] - a) <= max_dt, order[pick], -1)


def read_tum_rgbd(folder: Path, max_dt: float = 0.02) -> GroundTruth:
    """Read a TUM RGB-D folder (``rgb.txt``, ``groundtruth.txt``, optional ``depth.txt``, ``intrinsics.json``).

    Each RGB frame takes the ground-truth pose and the depth image nearest in time (within ``max_dt`` s).
    Frames without a pose within ``max_dt`` are left out.
    """
    folder = Path(folder)
    rgb_list, gt_file = folder / "rgb.txt", folder / "groundtruth.txt"
    for needed in (rgb_list, gt_file):
        if not needed.is_file():
            raise DpsrInputError(f"{folder} is not a TUM RGB-D folder: {needed.name} is missing")
    rgb_stamps, rgb_files = _read_tum_list(rgb_list)
    gt_stamps, gt_c2w = read_tum_trajectory(gt_file)
    pose_idx = associate_timestamps(rgb_stamps, gt_stamps, max_dt)
    depth_paths: list[Path | None] = [None] * len(rgb_files)
    if (folder / "depth.txt").is_file():
        d_stamps, d_files = _read_tum_list(folder / "depth.txt")
        d_idx = associate_timestamps(rgb_stamps, d_stamps, max_dt)
        depth_paths = [folder / d_files[j] if j >= 0 else None for j in d_idx]
    keep = np.flatnonzero(pose_idx >= 0)
    if len(keep) == 0:
        raise DpsrInputError(f"no frame of {rgb_list} has a ground-truth pose within {max_dt} s")
    calib = read_intrinsics_json(folder / "intrinsics.json") if (folder / "intrinsics.json").is_file() else None
    return GroundTruth(
        names=[Path(rgb_files[k]).name for k in keep],
        c2w=gt_c2w[pose_idx[keep]],
        timestamps=rgb_stamps[keep],
        depth_paths=[depth_paths[k] for k in keep],
        calibration=calib,
        source=str(folder),
    )


# ------------------------------------------------------------------------------------------ transforms.json
def read_transforms_json(path: Path) -> GroundTruth:
    """Read a nerfstudio / instant-ngp ``transforms.json`` (OpenGL axes on disk, OpenCV axes returned)."""
    path = Path(path)
    data = _load_json(path)
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DpsrInputError(f"{path} has no 'frames' list")
    names, poses = [], []
    for k, fr in enumerate(frames):
        try:
            names.append(Path(fr["file_path"]).name)
            poses.append(opengl_to_opencv(np.asarray(fr["transform_matrix"], dtype=np.float64)))
        except (KeyError, TypeError, ValueError):
            raise DpsrInputError(f"{path}: frame {k} needs 'file_path' and a 4x4 'transform_matrix'") from None
    calib = None
    if "w" in data and "h" in data:
        w, h = _number(path, data, "w"), _number(path, data, "h")
        if "fl_x" in data:
            fx = _number(path, data, "fl_x")
            fy = _number(path, data, "fl_y") if "fl_y" in data else fx
        elif "camera_angle_x" in data:
            fx = fy = 0.5 * w / math.tan(_number(path, data, "camera_angle_x") / 2)
        else:
            fx = fy = 0.0
        if fx != 0.0:
            cx = _number(path, data, "cx") if "cx" in data else w / 2
            cy = _number(path, data, "cy") if "cy" in data else h / 2
            calib = checked_calibration(path, w, h, fx, fy, cx, cy, _distortion_from(data, path))
    return GroundTruth(names=names, c2w=np.stack(poses), calibration=calib, source=str(path))


def write_transforms_json(
    path: Path,
    file_paths: list[str],
    c2w: np.ndarray,
    calib: Calibration,
    held_out: np.ndarray | None = None,
    ply_file: str | None = None,
) -> None:
    """Write a nerfstudio ``transforms.json`` (poses converted to OpenGL axes, as that format wants), whole.

    ``held_out`` (per frame) adds nerfstudio's ``train_filenames`` / ``val_filenames`` / ``test_filenames`` split;
    ``ply_file`` (relative to the file) is its ``ply_file_path``, the points splatfacto starts from.
    """
    K = calib.intrinsics
    data: dict = {"camera_model": "OPENCV", "w": calib.width, "h": calib.height}
    data.update(fl_x=K.fx, fl_y=K.fy, cx=K.cx, cy=K.cy)
    data.update(dict(zip(_DISTORTION_KEYS, calib.distortion or (0.0,) * 5)))
    data["frames"] = [
        {"file_path": fp, "transform_matrix": opencv_to_opengl(T).tolist()} for fp, T in zip(file_paths, c2w)
    ]
    if held_out is not None:
        data["train_filenames"] = [fp for fp, held in zip(file_paths, held_out) if not held]
        data["test_filenames"] = [fp for fp, held in zip(file_paths, held_out) if held]
        data["val_filenames"] = data["test_filenames"]
    if ply_file is not None:
        data["ply_file_path"] = ply_file
    write_text_atomic(Path(path), json.dumps(data, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------------- COLMAP
def is_colmap_model(folder: Path) -> bool:
    """Whether ``folder`` holds a COLMAP sparse model (binary or text)."""
    folder = Path(folder)
    return any((folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file() for ext in (".bin", ".txt"))


def colmap_camera_to_calibration(camera) -> Calibration:
    """A pycolmap camera of a pinhole-family model to a :class:`Calibration` (distortion as OpenCV's)."""
    model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    p = [float(v) for v in camera.params]
    dist = None
    if model == "SIMPLE_PINHOLE":
        K = Intrinsics(p[0], p[0], p[1], p[2])
    elif model == "PINHOLE":
        K = Intrinsics(p[0], p[1], p[2], p[3])
    elif model == "SIMPLE_RADIAL":
        K, dist = Intrinsics(p[0], p[0], p[1], p[2]), (p[3], 0.0, 0.0, 0.0, 0.0)
    elif model == "RADIAL":
        K, dist = Intrinsics(p[0], p[0], p[1], p[2]), (p[3], p[4], 0.0, 0.0, 0.0)
    elif model == "OPENCV":
        K, dist = Intrinsics(p[0], p[1], p[2], p[3]), (p[4], p[5], p[6], p[7], 0.0)
    elif model == "FULL_OPENCV":
        K, dist = Intrinsics(p[0], p[1], p[2], p[3]), (p[4], p[5], p[6], p[7], p[8])
    else:
        raise DpsrInputError(f"COLMAP camera model {model} is not supported (use a pinhole or OpenCV model)")
    if dist is not None and not any(dist):
        dist = None
    return Calibration(int(camera.width), int(camera.height), K, dist)


def rigid3d_to_c2w(cam_from_world) -> np.ndarray:
    """A pycolmap ``Rigid3d`` cam_from_world (attribute or, in pycolmap 4, method result) to c2w 4x4."""
    return cam_from_world_to_c2w(np.asarray(cam_from_world.matrix()))


def read_colmap_model(folder: Path) -> GroundTruth:
    """Read a COLMAP sparse model through pycolmap: registered images, their poses and the first camera."""
    import pycolmap

    folder = Path(folder)
    if not is_colmap_model(folder):
        raise DpsrInputError(f"{folder} is not a COLMAP model (cameras and images .bin/.txt are missing)")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises its own runtime errors on malformed files
        raise DpsrInputError(f"cannot read COLMAP model {folder}: {exc}") from None
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise DpsrInputError(f"COLMAP model {folder} has no registered image")
    poses = []
    for im in images:
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        poses.append(rigid3d_to_c2w(cfw))
    calib = colmap_camera_to_calibration(rec.cameras[images[0].camera_id])
    return GroundTruth(
        names=[Path(im.name).name for im in images], c2w=np.stack(poses), calibration=calib, source=str(folder)
    )


# -------------------------------------------------------------------------------------------------- dispatch
def load_ground_truth(path: Path) -> GroundTruth:
    """Read ground truth from whatever ``path`` is: a TUM RGB-D or dpsr synthetic folder, a
    ``transforms.json`` (or a folder holding one), a COLMAP model folder, or a TUM trajectory file."""
    path = Path(path)
    if not path.exists():
        raise DpsrInputError(f"ground truth {path} does not exist")
    if path.is_file():
        return read_transforms_json(path) if path.suffix == ".json" else _trajectory_only(path)
    if (path / "rgb.txt").is_file() and (path / "groundtruth.txt").is_file():
        return read_tum_rgbd(path)
    if (path / "transforms.json").is_file():
        return read_transforms_json(path / "transforms.json")
    for candidate in (path, path / "sparse" / "0", path / "sparse"):
        if is_colmap_model(candidate):
            return read_colmap_model(candidate)
    raise DpsrInputError(
        f"cannot tell what ground truth {path} is: expected rgb.txt + groundtruth.txt, transforms.json, "
        "a COLMAP model, or a TUM trajectory file"
    )


def _trajectory_only(path: Path) -> GroundTruth:
    stamps, c2w = read_tum_trajectory(path)
    return GroundTruth(names=[], c2w=c2w, timestamps=stamps, source=str(path))
