"""HDF5 stage artifacts: self-describing, fingerprinted, written atomically.

Every artifact carries these root attributes (layout in docs/artifacts.md):

``dpsr_stage``, ``schema_version``, ``dpsr_version``, ``created_utc``, ``config`` (JSON of the stage's
full options), ``inputs`` (JSON list of ``{path, sha256, stage}``), ``frames_fingerprint`` and
``frames_source``; and, when the stage worked on frames, a ``/frames`` group with their names, content
hashes and intrinsics.

Every writer goes one way (:func:`reserve_output`, then :func:`create_artifact` or :func:`resumable_artifact`):
the output is checked before any work (not a folder, its folder creatable and writable) and locked
(``<name>.lock`` beside it, an advisory lock that dies with its process, so a second run on the same output is
refused, naming the first's pid); the data goes to ``<name>.tmp``; a stage that writes frame by frame marks
each frame complete only after its data is flushed, with a checksum that a resumed run verifies
(:func:`write_frame`, :func:`completed_frames`); the file is fsynced, renamed into place and the folder
fsynced. An interrupted run never leaves a file at the output path. Readers refuse, with one line naming the
file, anything that is not an artifact, of another stage, of a newer schema, or computed from other frames.
"""

from __future__ import annotations

import dataclasses
import enum
import errno
import fcntl
import hashlib
import json
import os
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .. import __version__
from .atomic import commit_tmp
from .errors import ArtifactError, DpsrInputError
from .frames import FrameSet
from .geometry import Intrinsics

DEFAULT_SCHEMA_VERSION = 1
# A track's per-frame state (/track/state): what its pose rests on. Fit reads it to weigh the track's motions.
TRACKED, ROTATION_ONLY, LOST = 0, 1, 2
FRAME_STATES = ("tracked", "rotation-only", "lost")
_STR = h5py.string_dtype()
_LOCKS: dict[Path, int] = {}  # outputs this process holds: resolved path -> open lock file
_hdf5_state = {"broken": False}  # a file could not be closed after a failed write (see hdf5_broken)


def reserve_output(path: Path, example_name: str = "out.h5") -> Path:
    """Check that ``path`` can be written, and lock it for this process, before any work.

    Creates missing parent folders. Refuses (``DpsrInputError``, one line) an existing folder at ``path``, a
    parent that cannot be created or written (a read-only file system), and an output that another process
    is writing. Holding the lock already is fine; :func:`release_output` (or the process's end) frees it.
    ``example_name`` is the file the refusal of a folder suggests.
    """
    path = Path(path)
    if path.is_dir():
        raise DpsrInputError(f"{path} is a folder; give the file to write, such as {path / example_name}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DpsrInputError(f"cannot create the folder {path.parent} for {path}: {exc.strerror or exc}") from None
    key = path.resolve()
    if key in _LOCKS:
        return path
    lock = path.with_name(path.name + ".lock")
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise DpsrInputError(f"cannot write {path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DpsrInputError(
                f"{path} is being written by another process (pid {owner}); wait for it, or write elsewhere"
            ) from None
        # The lock file may have been removed by the process that held it just before we locked it.
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _LOCKS[key] = fd
    return path


@contextmanager
def reserved(path: Path, example_name: str = "out.h5") -> Iterator[Path]:
    """:func:`reserve_output` for the length of a block (a stage's whole run); a lock held before is kept."""
    held = Path(path).resolve() in _LOCKS
    reserve_output(path, example_name)
    try:
        yield Path(path)
    finally:
        if not held:
            release_output(path)


def release_output(path: Path) -> None:
    """Free the lock :func:`reserve_output` took (and remove the lock file)."""
    path = Path(path)
    fd = _LOCKS.pop(path.resolve(), None)
    if fd is not None:
        path.with_name(path.name + ".lock").unlink(missing_ok=True)
        os.close(fd)


def is_disk_full(exc: BaseException) -> bool:
    """Whether an exception (or one it arose from) reports a full disk; HDF5 puts errno 28 in its message."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(exc) or "errno = 28" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__  # type: ignore[assignment]
    return False


@dataclass(frozen=True)
class InputRef:
    """One input an artifact was computed from."""

    path: str
    sha256: str
    stage: str

    @classmethod
    def of(cls, path: Path, stage: str | None = None) -> InputRef:
        """Fingerprint ``path``; ``stage`` defaults to the artifact's own ``dpsr_stage`` attr if it has one."""
        path = Path(path)
        if stage is None:
            stage = read_header(path).stage if path.suffix == ".h5" else "file"
        return cls(str(path), file_sha256(path), stage)


@dataclass(frozen=True)
class ArtifactHeader:
    """The provenance part of an artifact, as read back."""

    path: Path
    stage: str
    schema_version: int
    dpsr_version: str
    created_utc: str
    config: dict[str, Any]
    inputs: list[dict[str, str]]
    frames_fingerprint: str
    frames_source: str
    frame_names: list[str]


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def config_to_json(config: Any) -> str:
    """JSON of a dataclass config (paths, tuples and enums made plain)."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, dict):
            return {str(k): plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, enum.Enum):
            return value.value
        if isinstance(value, np.generic):
            return value.item()
        return value

    return json.dumps(plain(config), sort_keys=True)


def _write_provenance(
    f: h5py.File, stage: str, config: Any, frames: FrameSet | None, inputs: Sequence[InputRef], schema_version: int
) -> None:
    f.attrs["dpsr_stage"] = stage
    f.attrs["schema_version"] = schema_version
    f.attrs["dpsr_version"] = __version__
    f.attrs["created_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    f.attrs["config"] = config_to_json(config)
    f.attrs["inputs"] = json.dumps([dataclasses.asdict(i) for i in inputs])
    f.attrs["frames_fingerprint"] = frames.fingerprint if frames is not None else ""
    f.attrs["frames_source"] = str(frames.source) if frames is not None else ""
    if frames is not None:
        write_frames_group(f, frames)


@contextmanager
def create_artifact(
    path: Path,
    stage: str,
    config: Any,
    *,
    frames: FrameSet | None = None,
    inputs: Sequence[InputRef] = (),
    schema_version: int = DEFAULT_SCHEMA_VERSION,
) -> Iterator[h5py.File]:
    """Open ``path + '.tmp'`` for writing with the provenance attrs set; rename it to ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    path = reserve_output(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        f = h5py.File(tmp, "w")
        try:
            _write_provenance(f, stage, config, frames, inputs, schema_version)
            yield f
        except BaseException:
            _close_after_failure(f)
            raise
        f.close()
        commit_tmp(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        release_output(path)


def _close_after_failure(f: h5py.File) -> None:
    """Close after a failed write (a full disk): HDF5's close may then fail too, and the first error is the one
    to report."""
    try:
        f.close()
    except Exception:
        _hdf5_state["broken"] = True


def hdf5_broken() -> bool:
    """Whether a file failed to close after a failed write. HDF5 then holds it open in a state its own exit
    handler crashes on (a segfault after the error line), so the CLI ends such a process at once."""
    return _hdf5_state["broken"]


@contextmanager
def resumable_artifact(
    path: Path,
    stage: str,
    config: Any,
    *,
    frames: FrameSet,
    inputs: Sequence[InputRef] = (),
    schema_version: int = DEFAULT_SCHEMA_VERSION,
) -> Iterator[tuple[h5py.File, bool]]:
    """Like :func:`create_artifact`, but an interrupted run keeps its ``.tmp`` file, and a later run with the
    same stage, config, inputs and frames continues in it.

    Yields:
        ``(file, resumed)``: the stage records its own progress in the file and skips what is done.
    """
    path = reserve_output(path)
    tmp = path.with_name(path.name + ".tmp")
    f, resumed = None, False
    try:
        if tmp.exists():
            try:
                f = h5py.File(tmp, "a")
                same = (
                    f.attrs.get("dpsr_stage") == stage
                    and f.attrs.get("schema_version") == schema_version
                    and f.attrs.get("config") == config_to_json(config)
                    and f.attrs.get("inputs") == json.dumps([dataclasses.asdict(i) for i in inputs])
                    and f.attrs.get("frames_fingerprint") == frames.fingerprint
                )
                if not same:
                    f.close()
                    f = None
            except (OSError, RuntimeError, KeyError):  # a partial file too damaged to open: start again
                f = None
            resumed = f is not None
        if f is None:
            f = h5py.File(tmp, "w")
            _write_provenance(f, stage, config, frames, inputs, schema_version)
        try:
            yield f, resumed
        except BaseException:
            _close_after_failure(f)  # the .tmp is kept: not at the output path, it cannot pass for a finished artifact
            raise
        f.close()
        commit_tmp(tmp, path)
    finally:
        release_output(path)


def frame_checksum(*arrays: np.ndarray) -> int:
    """CRC-32 of arrays' bytes: a frame's data as written, to be checked when a run resumes."""
    crc = 0
    for a in arrays:
        crc = zlib.crc32(np.ascontiguousarray(a).tobytes(), crc)
    return crc


def write_frame(group: h5py.Group, k: int, **data: np.ndarray) -> None:
    """Write frame ``k`` of each named dataset of ``group``, flush, and only then mark it complete (``done``,
    ``checksum`` of the data as stored): a failure before the mark leaves the frame to be redone."""
    stored = []
    for name, value in data.items():
        dataset = group[name]
        value = np.asarray(value, dtype=dataset.dtype)
        dataset[k] = value
        stored.append(value)
    group.file.flush()
    group["checksum"][k] = frame_checksum(*stored)
    group["done"][k] = True
    group.file.flush()


def completed_frames(group: h5py.Group, names: Sequence[str]) -> np.ndarray:
    """``[N]`` bool: frames marked done whose data (datasets ``names``) still match their checksum."""
    done = group["done"][()].copy()
    checksums = group["checksum"][()]
    for k in np.flatnonzero(done):
        try:
            done[k] = frame_checksum(*(group[name][k] for name in names)) == checksums[k]
        except (OSError, RuntimeError):
            done[k] = False
    return done


def write_frames_group(f: h5py.File, frames: FrameSet) -> None:
    """``/frames``: names, sha1 content hashes and intrinsics at the working resolution."""
    g = f.create_group("frames")
    g.create_dataset("names", data=np.array(frames.names, dtype=object), dtype=_STR)
    g.create_dataset("sha1", data=np.array(frames.hashes, dtype=object), dtype=_STR)
    k = g.create_dataset("intrinsics", data=frames.intrinsics.as_array())
    k.attrs["order"] = "fx fy cx cy"
    k.attrs["units"] = "pixels; pixel centres at +0.5"
    k.attrs["width"] = frames.width
    k.attrs["height"] = frames.height
    k.attrs["source"] = frames.intrinsics_source
    t = g.create_dataset("timestamps", data=frames.timestamps)
    t.attrs["units"] = "s"
    t.attrs["source"] = frames.timestamps_source


def read_frames_intrinsics(f: h5py.File) -> tuple[Intrinsics, str]:
    """The intrinsics ``/frames`` records (at the artifact's working resolution) and where they came from."""
    recorded = Intrinsics(*read_array(f, "frames/intrinsics").tolist())
    return recorded, str(f["frames/intrinsics"].attrs.get("source", "not recorded"))


def _open(path: Path) -> h5py.File:
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"artifact {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError:
        raise ArtifactError(f"{path} is not a readable HDF5 file (truncated or corrupt)") from None


def _header_from(f: h5py.File, path: Path) -> ArtifactHeader:
    attrs = f.attrs
    if "dpsr_stage" not in attrs:
        raise ArtifactError(f"{path} is not a dpsr artifact (no dpsr_stage attribute)")
    try:
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["frames/names"][()]] if "frames" in f else []
        return ArtifactHeader(
            path=path,
            stage=str(attrs["dpsr_stage"]),
            schema_version=int(attrs["schema_version"]),
            dpsr_version=str(attrs["dpsr_version"]),
            created_utc=str(attrs["created_utc"]),
            config=json.loads(attrs["config"]),
            inputs=json.loads(attrs["inputs"]),
            frames_fingerprint=str(attrs["frames_fingerprint"]),
            frames_source=str(attrs.get("frames_source", "")),
            frame_names=names,
        )
    except (KeyError, ValueError, TypeError, OSError) as exc:
        raise ArtifactError(f"{path} is a damaged dpsr artifact ({exc})") from None


def read_header(path: Path) -> ArtifactHeader:
    """Read and check the provenance attrs of any dpsr artifact."""
    with _open(path) as f:
        return _header_from(f, Path(path))


def check_header(
    header: ArtifactHeader,
    stage: str | Sequence[str] | None,
    schema_version: int,
    frames: FrameSet | None,
) -> None:
    """Refuse an artifact of another stage, of a newer schema, or computed from other frames."""
    name = header.path.name
    stages = (stage,) if isinstance(stage, str) else tuple(stage or ())
    if stages and header.stage not in stages:
        raise ArtifactError(f"{name} is a '{header.stage}' artifact; expected {' or '.join(repr(s) for s in stages)}")
    if header.schema_version > schema_version:
        raise ArtifactError(
            f"{name}: schema {header.schema_version} is newer than this dpsr ({schema_version}); upgrade dpsr"
        )
    if frames is not None and header.frames_fingerprint != frames.fingerprint:
        raise ArtifactError(_frames_mismatch(header, frames))


def _frames_mismatch(header: ArtifactHeader, frames: FrameSet) -> str:
    name, theirs = header.path.name, header.frame_names
    there = header.frames_source or "other frames"
    if len(theirs) != len(frames):
        return f"{name} was computed from {len(theirs)} frames of {there}; {frames.source} has {len(frames)}"
    for k, (a, b) in enumerate(zip(theirs, frames.names)):
        if a != b:
            return f"{name} was computed from other frames: frame {k} is {a} there, {b} in {frames.source}"
    return f"{name} was computed from frames of {there} whose contents differ from those in {frames.source}"


@contextmanager
def open_artifact(
    path: Path,
    stage: str | Sequence[str] | None = None,
    *,
    frames: FrameSet | None = None,
    schema_version: int = DEFAULT_SCHEMA_VERSION,
) -> Iterator[tuple[h5py.File, ArtifactHeader]]:
    """Open an artifact for reading after checking its stage, schema and frame fingerprint.

    Yields:
        ``(file, header)``; the file closes when the block ends.
    """
    path = Path(path)
    f = _open(path)
    try:
        header = _header_from(f, path)
        check_header(header, stage, schema_version, frames)
        yield f, header
    finally:
        f.close()


def read_array(f: h5py.File, key: str, *, finite: bool = True) -> np.ndarray:
    """Read dataset ``key``, refusing a missing one and (by default) one holding NaN or inf."""
    name = Path(f.filename).name
    if key not in f:
        raise ArtifactError(f"{name} has no dataset {key!r}")
    try:
        data = f[key][()]
    except OSError:
        raise ArtifactError(f"{name}: dataset {key!r} cannot be read (truncated or corrupt)") from None
    if finite and np.issubdtype(np.asarray(data).dtype, np.floating) and not np.isfinite(data).all():
        raise DpsrInputError(f"{name}: dataset {key!r} holds NaN or inf values")
    return data


class FrameReader:
    """Frame-by-frame float32 reads of an ``[N, H, W]`` dataset of an open artifact, the last few kept decoded.

    For stages that visit frames in order: a 1,000-frame depth artifact read whole (``inv_depth`` and
    ``confidence``) held about 200 MB of the track's peak. The whole dataset is checked for NaN and inf here,
    a block of frames at a time, so a bad value is refused before any work starts.
    """

    def __init__(self, f: h5py.File, key: str, keep: int = 8, blank: np.ndarray | None = None) -> None:
        """``blank``: ``[N]`` bool, frames to read as zeros whatever they hold."""
        name = Path(f.filename).name
        if key not in f:
            raise ArtifactError(f"{name} has no dataset {key!r}")
        self._data, self._keep = f[key], keep
        self._blank = np.zeros(len(self._data), bool) if blank is None else np.asarray(blank, bool)
        self._cache: dict[int, np.ndarray] = {}
        block = max(1, (64 << 20) // max(1, self._data[0].nbytes * 4))  # about 64 MB of float32 at a time
        try:
            for lo in range(0, len(self._data), block):
                if not np.isfinite(self._data[lo : lo + block]).all():
                    raise DpsrInputError(f"{name}: dataset {key!r} holds NaN or inf values")
        except OSError:
            raise ArtifactError(f"{name}: dataset {key!r} cannot be read (truncated or corrupt)") from None

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self._data.shape)

    def __len__(self) -> int:
        return len(self._data)

    def __getitem__(self, k: int) -> np.ndarray:
        """Frame ``k`` as a read-only float32 array."""
        k = int(k)
        if k not in self._cache:
            if len(self._cache) >= self._keep:
                del self._cache[next(iter(self._cache))]  # the oldest read
            if self._blank[k]:
                frame = np.zeros(self._data.shape[1:], np.float32)
            else:
                frame = np.asarray(self._data[k], dtype=np.float32)
            frame.flags.writeable = False
            self._cache[k] = frame
        return self._cache[k]


def describe(path: Path) -> dict[str, Any]:
    """Everything ``dpsr info`` prints: the header plus every dataset's shape, dtype and attrs."""
    path = Path(path)
    with _open(path) as f:
        header = _header_from(f, path)
        datasets: list[dict[str, Any]] = []
        groups: list[dict[str, Any]] = []

        def visit(name: str, obj: Any) -> None:
            attrs = {k: _attr_plain(v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                datasets.append({"name": name, "shape": list(obj.shape), "dtype": str(obj.dtype), "attrs": attrs})
            elif attrs:
                groups.append({"name": name, "attrs": attrs})

        f.visititems(visit)
    info = dataclasses.asdict(header)
    info["path"] = str(path)
    info["n_frames"] = len(info.pop("frame_names"))
    info["groups"] = groups
    info["datasets"] = datasets
    return info


def _attr_plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
