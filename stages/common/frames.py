"""Frame sets: a folder of images or a video, at a working resolution, with intrinsics and fingerprints.

Intrinsics are taken from the first of these that exists:

1. ``--intrinsics fx,fy,cx,cy`` (pixels of the original images);
2. ``intrinsics.json`` in the frames folder or beside it;
3. a COLMAP ``cameras.txt``/``.bin`` (in the folder, beside it, or in ``sparse/0`` beside it);
4. a ``transforms.json`` in the folder or beside it;
5. a guess from ``--fov`` (horizontal, degrees; 60 when not given: the stages that need a calibration refuse
   that default, COLMAP starts from it).

Known OpenCV distortion is removed once, on load, at the original resolution; the undistorted images
keep the same pinhole intrinsics.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from . import progress
from .datasets import (
    frame_timestamps,
    is_colmap_model,
    listed_timestamps,
    name_timestamps,
    read_colmap_model,
    read_intrinsics_json,
    read_transforms_json,
)
from .errors import DpsrInputError
from .geometry import Calibration, Intrinsics

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
DEFAULT_FOV_DEG = 60.0
log = logging.getLogger("dpsr")
GUESSED = "default guess"  # intrinsics_source of frames that had no calibration and no --fov
_IMAGE_SUBFOLDERS = ("images", "rgb")


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2.png`` before ``frame10.png``."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def frames_fingerprint(names: list[str], hashes: list[str]) -> str:
    """sha256 over the ordered frame names and their content hashes."""
    h = hashlib.sha256()
    for name, digest in zip(names, hashes):
        h.update(name.encode())
        h.update(b"\0")
        h.update(digest.encode())
        h.update(b"\n")
    return h.hexdigest()


@dataclass
class FrameSet:
    """An ordered set of frames at one working resolution.

    Images are decoded on demand by :meth:`read`, so a long sequence never sits in memory whole
    (video frames are the exception: a video cannot be seeked cheaply, so they are kept decoded, at the
    working resolution).

    Attributes:
        source: the folder or video the frames came from.
        names: frame file names (or ``<video stem>_NNNNNN`` for video), in order.
        hashes: sha1 of each frame's file bytes (of the decoded pixels for video).
        width, height: working resolution in pixels.
        intrinsics: pinhole intrinsics at the working resolution.
        calibration: the camera at the original resolution, distortion included.
        intrinsics_source: where the intrinsics came from, for the log and the artifacts.
        paths: the image files (empty for a video).
        frame_rate: a video's frames per second (None for a folder of images).
        listed_timestamps: the frames' times as an ``rgb.txt`` beside them lists them (TUM, dpsr scenes).
    """

    source: Path
    names: list[str]
    hashes: list[str]
    width: int
    height: int
    intrinsics: Intrinsics
    calibration: Calibration
    intrinsics_source: str
    paths: list[Path] = field(default_factory=list)
    frame_rate: float | None = None
    listed_timestamps: np.ndarray | None = field(default=None, repr=False)
    _video: list[np.ndarray] = field(default_factory=list, repr=False)
    _maps: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def intrinsics_known(self) -> bool:
        """Whether the intrinsics come from a calibration (a file or ``--intrinsics``), not a field-of-view guess."""
        return not (self.intrinsics_source.startswith("--fov") or self.intrinsics_guessed)

    @property
    def intrinsics_guessed(self) -> bool:
        """Whether the intrinsics are the default field of view: no calibration was found and no ``--fov`` given."""
        return self.intrinsics_source.startswith(GUESSED)

    @property
    def fingerprint(self) -> str:
        """See :func:`frames_fingerprint`."""
        return frames_fingerprint(self.names, self.hashes)

    @property
    def timestamps(self) -> np.ndarray:
        """Each frame's time in seconds: from the ``rgb.txt`` of a TUM or dpsr scene, from a video's frame rate,
        else from the names (see :func:`frame_timestamps`)."""
        if self.listed_timestamps is not None:
            return self.listed_timestamps
        if self.frame_rate:
            return np.arange(len(self.names)) / self.frame_rate
        return frame_timestamps(self.names)

    @property
    def timestamps_source(self) -> str:
        """Where :attr:`timestamps` come from, for the log and the artifacts."""
        if self.listed_timestamps is not None:
            return "the rgb.txt beside the frames"
        if self.frame_rate:
            return f"the video's frame rate, {self.frame_rate:g} per second"
        return "the file names, as seconds" if name_timestamps(self.names) is not None else "nothing: numbered at 10 Hz"

    def with_intrinsics(self, intrinsics: Intrinsics, source: str) -> FrameSet:
        """These frames with other pinhole intrinsics (at the working resolution), as ``--intrinsics`` gives them:
        for frames whose own are the default guess, which have no distortion to undo."""
        original = intrinsics.scaled(self.calibration.width / self.width, self.calibration.height / self.height)
        calibration = Calibration(self.calibration.width, self.calibration.height, original)
        return replace(self, intrinsics=intrinsics, calibration=calibration, intrinsics_source=source, _maps=None)

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` as ``uint8 [H, W, 3]`` RGB at the working resolution, undistorted."""
        if self._video:
            return self._video[index]
        bgr = cv2.imread(str(self.paths[index]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DpsrInputError(f"cannot read image {self.paths[index]} (corrupt or not an image)")
        return self._prepare(bgr)

    def read_float(self, index: int) -> np.ndarray:
        """Frame ``index`` as ``float32 [H, W, 3]`` RGB in [0, 1]."""
        return self.read(index).astype(np.float32) / 255.0

    def _prepare(self, bgr: np.ndarray) -> np.ndarray:
        if self._maps is not None:
            bgr = cv2.remap(bgr, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if (bgr.shape[1], bgr.shape[0]) != (self.width, self.height):
            bgr = cv2.resize(bgr, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(bgr[..., ::-1])


def working_size(width: int, height: int, size: tuple[int, int] | None, max_side: int | None) -> tuple[int, int]:
    """The working resolution: ``size`` exactly, else shrunk so the longer side is at most ``max_side``."""
    if size is not None:
        w, h = size
        if w < 8 or h < 8:
            raise DpsrInputError(f"--size must be at least 8x8, got {w}x{h}")
        return int(w), int(h)
    if max_side is not None and max(width, height) > max_side:
        s = max_side / max(width, height)
        return max(8, round(width * s)), max(8, round(height * s))
    return width, height


def parse_size(text: str | None) -> tuple[int, int] | None:
    """Parse ``WxH`` (``320x240``) or return ``None``."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise DpsrInputError(f"size must look like 320x240, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_intrinsics(text: str | None) -> tuple[float, float, float, float] | None:
    """Parse ``fx,fy,cx,cy`` (pixels, as :attr:`FrameOptions.intrinsics` holds them) or return ``None``."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[0] <= 0 or values[1] <= 0:
        raise DpsrInputError(f"--intrinsics must be fx,fy,cx,cy in pixels with positive focal lengths, got {text!r}")
    return tuple(values)  # type: ignore[return-value]


def load_frames(
    path: Path,
    *,
    size: tuple[int, int] | None = None,
    max_side: int | None = None,
    intrinsics: Intrinsics | None = None,
    fov: float | None = None,
) -> FrameSet:
    """Load and validate a folder of frames (natural sort) or a video.

    A folder without images but with an ``images/`` or ``rgb/`` subfolder (a dpsr synthetic scene, a TUM
    RGB-D folder) is read through that subfolder. Every image is decoded once here, to refuse corrupt
    files and mixed resolutions before any stage starts work.

    Raises:
        DpsrInputError: missing path, no images, fewer than 2 frames, an unreadable image, mixed resolutions.
    """
    path = Path(path)
    if max_side is not None and max_side < 8:
        raise DpsrInputError(f"--max-side must be at least 8 pixels (or 0 to keep the original size), got {max_side}")
    if fov is not None and not 1.0 < fov < 179.0:
        raise DpsrInputError(f"--fov must be within (1, 179) degrees, got {fov}")
    if not path.exists():
        raise DpsrInputError(f"frames folder {path} does not exist")
    if path.is_file():
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise DpsrInputError(f"{path} is neither a folder of frames nor a video ({', '.join(VIDEO_SUFFIXES)})")
        return _load_video(path, size, max_side, intrinsics, fov)
    files = _image_files(path)
    if not files:
        for sub in _IMAGE_SUBFOLDERS:
            if (path / sub).is_dir() and _image_files(path / sub):
                return load_frames(path / sub, size=size, max_side=max_side, intrinsics=intrinsics, fov=fov)
        raise DpsrInputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {path}")
    if len(files) < 2:
        raise DpsrInputError(f"need at least 2 frames, {path} has {len(files)}")
    hashes, first_shape = [], None
    for file in progress.track(files, f"checking {len(files)} frames"):
        data = file.read_bytes()
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        if img is None:
            raise DpsrInputError(f"cannot read image {file} (corrupt or not an image)")
        if first_shape is None:
            first_shape = img.shape[:2]
        elif img.shape[:2] != first_shape:
            raise DpsrInputError(
                f"mixed resolutions in {path}: {file.name} is {img.shape[1]}x{img.shape[0]}, "
                f"{files[0].name} is {first_shape[1]}x{first_shape[0]}"
            )
        hashes.append(hashlib.sha1(data).hexdigest())
    height, width = first_shape
    calib, source = _find_calibration(path, width, height, intrinsics, fov)
    w, h = working_size(width, height, size, max_side)
    return FrameSet(
        source=path,
        names=[f.name for f in files],
        hashes=hashes,
        width=w,
        height=h,
        intrinsics=calib.intrinsics.scaled(w / width, h / height),
        calibration=calib,
        intrinsics_source=source,
        paths=files,
        listed_timestamps=listed_timestamps(path, [f.name for f in files]),
        _maps=calib.undistortion_maps(),
    )


def _image_files(folder: Path) -> list[Path]:
    # Hidden files are skipped: macOS leaves an unreadable "._name.jpg" beside every image it copies to some disks.
    files = [
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


@contextmanager
def _quiet_stderr():
    """Silence the process's stderr (file descriptor 2) for a block: FFmpeg, inside OpenCV, prints its own
    complaints about a broken video there, beside dpsr's one-line error."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _load_video(path, size, max_side, intrinsics, fov) -> FrameSet:
    # Each frame is brought to the working size as it is decoded: a 2-minute 1080p phone video holds 22 GB of
    # full-size frames, 0.6 GB at 320x180.
    with _quiet_stderr():
        capture = cv2.VideoCapture(str(path))
    try:
        decoded = _decoded_frames(capture)
        first = next(decoded, None)
        if first is None:
            raise DpsrInputError(f"need at least 2 frames, could decode 0 from video {path}")
        height, width = first.shape[:2]
        calib, source = _find_calibration(path.parent, width, height, intrinsics, fov)
        w, h = working_size(width, height, size, max_side)
        frames = FrameSet(
            source=path,
            names=[],
            hashes=[],
            width=w,
            height=h,
            intrinsics=calib.intrinsics.scaled(w / width, h / height),
            calibration=calib,
            intrinsics_source=source,
            frame_rate=capture.get(cv2.CAP_PROP_FPS) or None,
            _maps=calib.undistortion_maps(),
        )
        expected = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None  # the container's count: an estimate
        for bgr in progress.track(itertools.chain([first], decoded), f"decoding {path.name}", total=expected):
            frames.hashes.append(hashlib.sha1(bgr.tobytes()).hexdigest())
            frames._video.append(frames._prepare(bgr))
    finally:
        capture.release()
    if len(frames.hashes) < 2:
        raise DpsrInputError(f"need at least 2 frames, could decode {len(frames.hashes)} from video {path}")
    # The container's count is an estimate (variable frame rates), but a large shortfall is a damaged file.
    if expected is not None and len(frames.hashes) < 0.98 * expected - 2:
        log.warning(
            "decoded %d of the %d frames %s lists: the rest could not be read (a truncated or damaged file?)",
            len(frames.hashes),
            expected,
            path.name,
        )
    frames.names = [f"{path.stem}_{i:06d}" for i in range(len(frames.hashes))]
    return frames


def _decoded_frames(capture: cv2.VideoCapture, chunk: int = 8) -> Iterator[np.ndarray]:
    """The video's frames in order, decoded a few at a time with FFmpeg's complaints silenced; stderr is
    restored between chunks, so progress and warnings still reach it."""
    while capture.isOpened():
        with _quiet_stderr():
            frames = []
            while len(frames) < chunk:
                ok, bgr = capture.read()
                if not ok:
                    break
                frames.append(bgr)
        yield from frames
        if len(frames) < chunk:
            return


def _find_calibration(
    folder: Path, width: int, height: int, intrinsics: Intrinsics | None, fov: float | None
) -> tuple[Calibration, str]:
    """The camera at the original image size, and a note of where it came from."""
    if intrinsics is not None:
        return Calibration(width, height, intrinsics), "--intrinsics"
    places = (folder, folder.parent)
    for place in places:
        if (place / "intrinsics.json").is_file():
            return read_intrinsics_json(place / "intrinsics.json").resized(width, height), str(
                place / "intrinsics.json"
            )
    for place in (folder, folder.parent, folder.parent / "sparse" / "0"):
        if is_colmap_model(place):
            calib = read_colmap_model(place).calibration
            return calib.resized(width, height), f"COLMAP model {place}"  # type: ignore[union-attr]
    for place in places:
        tf = place / "transforms.json"
        if tf.is_file():
            calib = read_transforms_json(tf).calibration
            if calib is not None:
                return calib.resized(width, height), str(tf)
    if fov is None:
        fov = DEFAULT_FOV_DEG
        source = f"{GUESSED} ({fov:g} degree horizontal field of view)"
    else:
        source = f"--fov {fov:g}"
    try:
        return Calibration(width, height, Intrinsics.from_fov(width, height, fov)), source
    except ValueError as exc:
        raise DpsrInputError(str(exc)) from None


DEFAULT_MAX_SIDE = 320  # CPU-sized working resolution shared by every stage's default


@dataclass
class FrameOptions:
    """How a stage loads its frames; part of every stage's config.

    Attributes:
        size: exact working size ``(W, H)``; overrides ``max_side``.
        max_side: shrink so the longer side is at most this many pixels (0 = keep the original size).
        intrinsics: ``fx, fy, cx, cy`` of the original images, overriding any calibration file.
        fov: horizontal field of view guess in degrees, used when nothing else gives intrinsics.
    """

    size: tuple[int, int] | None = None
    max_side: int = DEFAULT_MAX_SIDE
    intrinsics: tuple[float, float, float, float] | None = None
    fov: float | None = None

    def load(self, path: Path) -> FrameSet:
        """Load ``path`` with these options (see :func:`load_frames`)."""
        K = Intrinsics(*self.intrinsics) if self.intrinsics is not None else None
        return load_frames(path, size=self.size, max_side=self.max_side or None, intrinsics=K, fov=self.fov)
