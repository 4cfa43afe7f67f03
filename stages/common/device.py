"""``--device auto|cpu|cuda`` and ``--seed``, resolved once for every stage."""

from __future__ import annotations

import functools
import os
import random

import numpy as np

from .errors import DpsrInputError

DEVICE_CHOICES = ("auto", "cpu", "cuda")


def resolve_device(name: str, required: bool = True) -> str:
    """Map ``auto|cpu|cuda`` to a torch device string, refusing ``cuda`` where there is none (with
    ``required=False``, for a stage with no device work, the name asked for is returned unchecked)."""
    import torch

    if name not in DEVICE_CHOICES:
        raise DpsrInputError(f"--device must be one of {', '.join(DEVICE_CHOICES)}, got {name!r}")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and required and not torch.cuda.is_available():
        raise DpsrInputError("--device cuda was asked for, but torch sees no CUDA device")
    return name


def available_cores() -> int:
    """The cores this process may run on (its affinity mask where the system has one, as in a container)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@functools.cache
def cpu_computes_bf16() -> bool:
    """Whether this CPU does bfloat16 arithmetic in hardware (AVX512-BF16 or AMX tiles). Elsewhere torch
    emulates it, far slower than float32, so optional bfloat16 work on the CPU runs in float32 there."""
    import torch

    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in checks)


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, numpy and torch; return a numpy generator for code that takes one explicitly."""
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def _libc():
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


def trim_memory() -> None:
    """Hand free heap pages back to the system now (glibc's ``malloc_trim``; no-op elsewhere).

    Training allocates tensors of a different size every step (masked samples), which fragments glibc's
    heap: a fit's resident memory grew from 1.9 to 5.9 GB over 400 steps; trimming every 100 steps kept it
    at 1.1-1.2 GB, at no measurable cost, where a fixed mmap threshold cost a quarter of the speed.
    """
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)
