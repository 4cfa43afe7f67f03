"""The pinhole camera's maths, once, for numpy arrays and torch tensors alike.

Conventions are those of :mod:`stages.common.geometry` (OpenCV axes, z-depth, pixel centres at +0.5).
Intrinsics may be given as an :class:`~stages.common.geometry.Intrinsics`, or as four numbers
``fx, fy, cx, cy`` (a tuple, an array or a tensor, which keeps the result differentiable in them).
Torch inputs give torch outputs (differentiable), numpy inputs numpy outputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .geometry import Intrinsics

MIN_DEPTH = 1e-6  # projections divide by at least this z; callers mask points behind it (see in_front)


def _focal_and_centre(K: Any) -> tuple[Any, Any, Any, Any]:
    if isinstance(K, Intrinsics):
        return K.fx, K.fy, K.cx, K.cy
    return K[0], K[1], K[2], K[3]


def _stack(parts: list, like: Any, axis: int = -1):
    if isinstance(like, np.ndarray):
        return np.stack(parts, axis)
    import torch

    return torch.stack(parts, axis)


def _at_least(z: Any, floor: float):
    return np.maximum(z, floor) if isinstance(z, np.ndarray) else z.clamp_min(floor)


def project(points: Any, K: Any) -> tuple[Any, Any]:
    """Camera-frame points ``[..., 3]`` to pixels ``[..., 2]`` and their z-depth ``[...]``.

    The division uses ``max(z, MIN_DEPTH)``, so the pixels of points at or behind the camera are finite but
    meaningless (and gradients stay finite): mask them with :func:`in_front` of the returned z.
    """
    fx, fy, cx, cy = _focal_and_centre(K)
    z = points[..., 2]
    safe = _at_least(z, MIN_DEPTH)
    return _stack([fx * points[..., 0] / safe + cx, fy * points[..., 1] / safe + cy], points), z


def in_front(z: Any) -> Any:
    """Whether z-depths are in front of the camera, where :func:`project` is meaningful."""
    return z > MIN_DEPTH


def backproject(uv: Any, depth: Any, K: Any) -> Any:
    """Pixels ``[..., 2]`` at z-depth ``[...]`` to camera-frame points ``[..., 3]``."""
    fx, fy, cx, cy = _focal_and_centre(K)
    return _stack([(uv[..., 0] - cx) / fx * depth, (uv[..., 1] - cy) / fy * depth, depth], uv)


def projection_jacobian(points: Any, K: Any) -> Any:
    """``d uv / d P`` ``[..., 2, 3]`` of camera-frame points (z at least ``MIN_DEPTH``)."""
    fx, fy, _, _ = _focal_and_centre(K)
    x, y, z = points[..., 0], points[..., 1], _at_least(points[..., 2], MIN_DEPTH)
    zero = 0 * z  # z is positive and finite here
    rows = [_stack([fx / z, zero, -fx * x / z**2], points), _stack([zero, fy / z, -fy * y / z**2], points)]
    return _stack(rows, points, -2)


def twist_jacobian(points: Any) -> Any:
    """``d(exp(delta) P) / d delta = [I | -[P]x]`` ``[..., 3, 6]`` of points, for a left twist ``(rho, omega)``."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    zero, one = 0 * z, 0 * z + 1
    rows = [[one, zero, zero, zero, z, -y], [zero, one, zero, -z, zero, x], [zero, zero, one, y, -x, zero]]
    return _stack([_stack(row, points) for row in rows], points, -2)


def pose_jacobian(points: Any, K: Any) -> Any:
    """``d uv / d delta`` ``[..., 2, 6]`` of camera-frame points for a left twist of their camera:
    ``projection_jacobian @ twist_jacobian``, multiplied out (every LM step of the trackers builds it)."""
    fx, fy, _, _ = _focal_and_centre(K)
    z = _at_least(points[..., 2], MIN_DEPTH)
    a, b, inverse_z = points[..., 0] / z, points[..., 1] / z, 1 / z
    zero, ab = 0 * z, a * b
    rows = [
        _stack([fx * inverse_z, zero, -fx * a * inverse_z, -fx * ab, fx * (1 + a * a), -fx * b], points),
        _stack([zero, fy * inverse_z, -fy * b * inverse_z, -fy * (1 + b * b), fy * ab, fy * a], points),
    ]
    return _stack(rows, points, -2)
