"""Camera motions through a scene: a walk along its path (smoothed turns, bobbing, sway, glances into rooms),
a hand-held camera turning in place, and an orbit around an object."""

from __future__ import annotations

import numpy as np

from ..common.geometry import so3_log
from .scenes import Scene, wall_clearance

STEP_M = 0.02
SMOOTH_SIGMA_M = 0.8
EYE_HEIGHT_M = 1.55
MOTIONS = ("walk", "handheld", "orbit")
FRAME_RATES_HZ = {"walk": 10.0, "handheld": 30.0, "orbit": 10.0}  # timestamps in rgb.txt / groundtruth.txt
HANDHELD_LIMITS_DEG = (60.0, 25.0, 20.0)  # how far a hand-held camera turns from its rest: yaw, pitch, roll
PIVOT_M = 0.12  # a hand-held camera turns about the wrist, this far behind its optical centre
ORBIT_RADII_M = (1.0, 3.0)
ORBIT_STEPS_DEG = (5.0, 15.0)
ORBIT_WALL_MARGIN_M = 0.4  # an orbit keeps this far from the walls
WALK_MARGIN_M = 0.5  # a walk starts and ends this far inside its path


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


def walk(
    scene: Scene, n_frames: int, rng: np.random.Generator, distance: float | None = None, glance_prob: float = 0.4
) -> np.ndarray:
    """``[n_frames, 4, 4]`` c2w poses at equal spacing over ``distance`` metres (default: the whole path)."""
    dense = _dense_path(scene.path)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    available = arc[-1] - 2 * WALK_MARGIN_M
    walked = available if distance is None else min(distance, available)
    s = WALK_MARGIN_M + np.linspace(0.0, walked, n_frames)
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


def angular_rates_deg(c2w: np.ndarray, rate_hz: float) -> np.ndarray:
    """``[N - 1]`` rotation rates between consecutive poses, degrees per second."""
    relative = np.einsum("nji,njk->nik", c2w[:-1, :3, :3], c2w[1:, :3, :3])
    return np.degrees(np.linalg.norm(so3_log(relative), axis=-1)) * rate_hz


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def handheld(
    scene: Scene,
    n_frames: int,
    rng: np.random.Generator,
    rate_hz: float = FRAME_RATES_HZ["handheld"],
    max_rate_deg_s: float = 60.0,
) -> np.ndarray:
    """``[n_frames, 4, 4]`` c2w poses of a camera held at a point of the path and turned in bursts about all three
    axes, as in TUM fr1/rpy: each burst turns smoothly to a new angle (within :data:`HANDHELD_LIMITS_DEG` of the
    rest) over 0.4-1.5 s, and the bursts are scaled so that the fastest turn is ``max_rate_deg_s``. The camera
    turns about a pivot :data:`PIVOT_M` behind it, which drifts by a few centimetres, so it also translates a
    little."""
    dense = _dense_path(scene.path)
    k = int(rng.integers(len(dense) // 4, max(len(dense) // 4 + 1, 3 * len(dense) // 4)))
    direction = dense[min(k + 1, len(dense) - 1)] - dense[max(k - 1, 0)]
    rest_yaw = np.arctan2(direction[1], direction[0]) + rng.uniform(-np.pi / 4, np.pi / 4)
    t = np.arange(n_frames) / rate_hz
    offsets = np.zeros((n_frames, 3))  # yaw, pitch, roll away from the rest
    for axis, limit in enumerate(np.deg2rad(HANDHELD_LIMITS_DEG)):
        angle, start = 0.0, rng.uniform(-0.5, 0.5)
        while start < t[-1]:
            duration = rng.uniform(0.4, 1.5)
            target = rng.uniform(-limit, limit)
            offsets[:, axis] += (target - angle) * _smoothstep((t - start) / duration)
            angle = target
            start += duration + rng.exponential(0.4)
    pivot_drift = 0.02 * np.sin(2 * np.pi * t[:, None] / rng.uniform(3, 8, 3) + rng.uniform(0, 2 * np.pi, 3))
    pivot = np.array([dense[k][0], dense[k][1], EYE_HEIGHT_M - 0.1]) + pivot_drift
    scale = 1.0
    for _ in range(4):  # the rate is nearly linear in the offsets' scale
        c2w = _turned(pivot, rest_yaw, np.deg2rad(-5.0), scale * offsets)
        scale *= max_rate_deg_s / angular_rates_deg(c2w, rate_hz).max()
    return _turned(pivot, rest_yaw, np.deg2rad(-5.0), scale * offsets)


def _turned(pivot: np.ndarray, rest_yaw: float, rest_pitch: float, offsets: np.ndarray) -> np.ndarray:
    """Cameras turned by ``offsets`` (yaw, pitch, roll) about ``pivot`` points behind them."""
    poses = []
    for p, (yaw, pitch, roll) in zip(pivot, offsets):
        c2w = _look_at(p, rest_yaw + yaw, rest_pitch + pitch, roll)
        c2w[:3, 3] = p + c2w[:3, 2] * PIVOT_M
        poses.append(c2w)
    return np.stack(poses)


def orbit_site(scene: Scene, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A centre (xy) in the open and a radius within :data:`ORBIT_RADII_M` that keeps an orbit
    :data:`ORBIT_WALL_MARGIN_M` from every wall; raises ``ValueError`` where the scene has no such space."""
    dense = _dense_path(scene.path)
    candidates = [dense[::10]] + [
        np.stack([door + into * d for d in (1.5, 2.0, 2.5, 3.0)]) for door, into in scene.doors
    ]
    points = np.concatenate(candidates)
    room = wall_clearance(scene, points) - ORBIT_WALL_MARGIN_M
    usable = np.flatnonzero(room >= ORBIT_RADII_M[0])
    if not len(usable):
        raise ValueError(
            f"the {scene.name} scene has no open space for an orbit of at least {ORBIT_RADII_M[0]} m radius"
        )
    pick = int(rng.choice(usable))
    return points[pick], float(rng.uniform(ORBIT_RADII_M[0], min(ORBIT_RADII_M[1], room[pick])))


def orbit(
    centre: np.ndarray, radius: float, target_height: float, n_frames: int, rng: np.random.Generator
) -> np.ndarray:
    """``[n_frames, 4, 4]`` c2w poses circling ``centre`` (xy) at ``radius`` metres, looking at the point
    ``target_height`` above it, with a fixed step of 5-15 degrees a frame, a little jitter in radius, height and
    aim, as a photographer walking round an object."""
    step = np.deg2rad(rng.uniform(*ORBIT_STEPS_DEG)) * rng.choice([-1.0, 1.0])
    angles = rng.uniform(0, 2 * np.pi) + step * np.arange(n_frames)
    phases = rng.uniform(0, 2 * np.pi, 3)
    k = np.arange(n_frames)
    r = radius * (1 + 0.04 * np.sin(2 * np.pi * k / 23 + phases[0]))
    height = EYE_HEIGHT_M - 0.1 + 0.08 * np.sin(2 * np.pi * k / 17 + phases[1])
    target = np.array([centre[0], centre[1], target_height])
    poses = []
    for a, rr, h, j in zip(angles, r, height, k):
        position = np.array([centre[0] + rr * np.cos(a), centre[1] + rr * np.sin(a), h])
        to_target = target - position
        yaw = np.arctan2(to_target[1], to_target[0]) + np.deg2rad(2.0) * np.sin(2 * np.pi * j / 13 + phases[2])
        pitch = np.arctan2(to_target[2], np.linalg.norm(to_target[:2]))
        poses.append(_look_at(position, yaw, pitch, np.deg2rad(rng.uniform(-1.5, 1.5))))
    return np.stack(poses)
