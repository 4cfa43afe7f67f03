"""Files written whole or not at all: under ``<name>.tmp``, fsynced, then renamed into place."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import DpsrInputError


def commit_tmp(tmp: Path, path: Path) -> None:
    """fsync the finished temporary file, rename it into place, and fsync the folder (durable on power loss)."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_text_atomic(path: Path, text: str) -> None:
    """Write a text file (a trajectory, a report) as the artifacts are: whole under ``.tmp``, fsynced, renamed."""
    write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write a file (a plot, a page) whole under ``.tmp``, fsynced, then renamed."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    commit_tmp(tmp, path)


@contextmanager
def output_folder(path: Path, what: str = "folder") -> Iterator[Path]:
    """Create the output folder ``path`` for a run; if the run fails, remove what it created that is still empty.

    A refused run thus leaves no empty folder behind. Files are never removed, nor a folder that was there before.
    """
    path = Path(path)
    missing = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DpsrInputError(f"cannot create the {what} {path}: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK):
        raise DpsrInputError(f"cannot write into the {what} {path}")
    try:
        yield path
    except BaseException:
        if missing:
            for root, _, _ in sorted(os.walk(path), key=lambda entry: -len(entry[0])):
                _remove_if_empty(Path(root))
            for folder in missing[1:]:
                _remove_if_empty(folder)
        raise


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:
        pass
