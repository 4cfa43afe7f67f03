"""The camera's walk along a scene's path: smoothed turns, bobbing, sway, and glances into rooms."""

from __future__ import annotations

import numpy as np

from .scenes import Scene

STEP_M = 0.02
SMOOTH_SIGMA_M = 0.8
EYE_HEIGHT_M = 1.55


def _dense_path(path: np.ndarray) -> np.ndarray:
    pts = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / STEP_M)))
        pts.append(a + (b - a) * np.linspace(0, 1, count + 1)[1:, None])
    dense = np.vstack([np.atleast_2d(p) for p in pts])
    # Gaussian smoothing rounds the corners; edges are extended straight so the ends do not shrink.
    sigma = SMOOTH_SIGMA_M / STEP_M
    half = int(3 * sigma)
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    start_dir, end_dir = dense[1] - dense[0], dense[-1] - dense[-2]
    pre = dense[0] - start_dir * np.arange(half, 0, -1)[:, None]
    post = dense[-1] + end_dir * np.arange(1, half + 1)[:, None]
    ext = np.vstack([pre, dense, post])
    smooth = np.stack([np.convolve(ext[:, k], kernel, mode="valid") for k in range(2)], -1)
    return smooth


def _look_at(position: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """c2w (OpenCV axes) in a z-up world for a camera at ``position`` with the given angles (radians)."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward], 1)
    T[:3, 3] = position
    return T


def walk(scene: Scene, n_frames: int, rng: np.random.Generator, distance: float | None = None, glance_prob: float = 0.4) -> np.ndarray:
    """``[n_frames, 4, 4]`` c2w poses at equal spacing over ``distance`` metres (default: the whole path)."""
    dense = _dense_path(scene.path)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    margin = 0.5
    available = arc[-1] - 2 * margin
    walked = available if distance is None else min(distance, available)
    s = margin + np.linspace(0.0, walked, n_frames)
    xy = np.stack([np.interp(s, arc, dense[:, k]) for k in range(2)], -1)
    tangent = np.gradient(dense, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    yaw = np.interp(s, arc, heading)
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], -1)

    phases = rng.uniform(0, 2 * np.pi, 5)
    yaw = yaw + np.deg2rad(3.0) * np.sin(2 * np.pi * s / 9.0 + phases[0])
    for centre, into_room in scene.doors:
        if rng.random() >= glance_prob:
            continue
        k = int(np.argmin(np.linalg.norm(dense - centre, axis=1)))
        side = np.sign(tangent[k, 0] * into_room[1] - tangent[k, 1] * into_room[0])
        amplitude = np.deg2rad(rng.uniform(35, 55)) * side
        yaw = yaw + amplitude * np.exp(-0.5 * ((s - arc[k]) / 1.5) ** 2)
    pitch = np.deg2rad(-4.0 + 2.0 * np.sin(2 * np.pi * s / 7.0 + phases[1]))
    roll = np.deg2rad(1.0 * np.sin(2 * np.pi * s / 5.0 + phases[2]))
    height = EYE_HEIGHT_M + 0.025 * np.sin(2 * np.pi * s / 1.4 + phases[3])
    xy = xy + normal * (0.08 * np.sin(2 * np.pi * s / 11.0 + phases[4]))[:, None]
    positions = np.concatenate([xy, height[:, None]], -1)
    return np.stack([_look_at(p, y, pt, r) for p, y, pt, r in zip(positions, yaw, pitch, roll)])


def path_length(scene: Scene) -> float:
    """Length in metres of the smoothed path the camera can walk."""
    return float(np.linalg.norm(np.diff(_dense_path(scene.path), axis=0), axis=1).sum())
