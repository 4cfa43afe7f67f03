"""``--device auto|cpu|cuda`` and ``--seed``, resolved once for every stage."""

from __future__ import annotations

import random

import numpy as np

from .errors import DpsrInputError

DEVICE_CHOICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> str:
    """Map ``auto|cpu|cuda`` to a torch device string, refusing ``cuda`` where there is none."""
    import torch

    if name not in DEVICE_CHOICES:
        raise DpsrInputError(f"--device must be one of {', '.join(DEVICE_CHOICES)}, got {name!r}")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise DpsrInputError("--device cuda was asked for, but torch sees no CUDA device")
    return name


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, numpy and torch; return a numpy generator for code that takes one explicitly."""
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)
