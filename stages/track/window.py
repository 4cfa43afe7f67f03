"""Windowed feature-metric bundle adjustment: keyframe poses, depth scales and the prior's shape, jointly.

Frame-to-frame tracking gives every new frame's points the depth of its own prior, brought to the
trajectory's scale by one fitted factor. A multi-view prior compresses depth (its optical flow is smoothed:
far too near, near too far). The one fitted factor then passes the compression into the next frame's scale, link after
link, and the trajectory shrinks. Here each window keyframe's points, back-projected with log inverse depth
``eta`` (``P = ray * exp(-eta)``), are aligned into every other window keyframe, and the free keyframes'
poses, one log-scale offset ``a_k`` per keyframe and one exponent ``gamma`` shared by the window minimise the
summed feature residuals, with

    ``eta_i = a_k + gamma (eta0_i - m_k)``   (``eta0``: the depths the adjustment starts from, ``m_k`` their median).

The shape has two numbers per keyframe, not one per point: points that no baseline constrains (those near the
direction of travel) cannot wander, and a fast turn's short baselines cannot overfit. The oldest ``fixed``
keyframes' poses hold the gauge (pose and scale). Weak pulls keep ``a_k`` near its start and ``gamma`` near 1
where the window says little. The tracker turns each window's ``gamma`` into an estimate of the prior's
exponent and applies it to the frames that follow (:class:`~stages.track.tracker.Tracker`).

Jacobians for a point hosted in keyframe h, seen in keyframe t (poses world-to-camera, left updates
``T <- exp(delta) T``; ``P_t = R_th P_h + t_th``; ``G = dF/du du/dP_t``):
``J_t = G [I | -[P_t]x]``, ``J_h = -G R_th [I | -[P_h]x]``, ``J_eta = -G R_th P_h``, and by the chain rule
``J_a = J_eta``, ``J_gamma = J_eta (eta0_i - m_h)``. Each is kept as ``dF/du`` times a pixel Jacobian, and the
normal equations are built from those factors (:func:`~stages.track.fba.normal_equations`). The system is small
(6 per free keyframe, 1 per keyframe, 1), so each LM step solves it densely.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
import torch

from ..common.camera import pose_jacobian, project, projection_jacobian, twist_jacobian
from ..common.geometry import invert_pose, motion, orthonormalize
from ..common.lie_torch import se3_exp
from .config import WindowConfig
from .fba import Prepared, feature_gradients, in_view, normal_equations, sample


@dataclass
class WindowFrame:
    """A keyframe in the window: its pose, its points and their reference features, its prepared maps."""

    index: int
    w2c: np.ndarray  # [4, 4] world to camera, float64
    rays: torch.Tensor  # [N, 3] with z = 1
    eta: torch.Tensor  # [N] log inverse depth
    refs: list[torch.Tensor]  # per level, coarse to fine: [N, D]
    confs: list[torch.Tensor]  # per level: [N]
    maps: list[Prepared]


class _Factors(NamedTuple):
    """An observation's Jacobians, each the feature gradient ``J_uv [N, D, 2]`` times a pixel Jacobian: w.r.t.
    the host's pose ``X_h [N, 2, 6]``, the target's pose ``X_t [N, 2, 6]``, the point's log inverse depth
    ``X_eta [N, 2]``."""

    J_uv: torch.Tensor
    X_h: torch.Tensor
    X_t: torch.Tensor
    X_eta: torch.Tensor


@dataclass
class _Observation:
    """Several host keyframes' points seen in one target keyframe, stacked; ``hosts`` gives each host's rows.

    The cost needs only ``r``, ``s`` and ``w``; the Jacobians are built on first use (a trial state whose step is
    rejected never needs them)."""

    hosts: list[tuple[int, int, int]]  # (host, first row, end row)
    target: int
    r: torch.Tensor  # [N, D]
    s: torch.Tensor  # [N] squared residual norm
    w: torch.Tensor  # [N] confidence x validity
    uv: torch.Tensor  # [N, 2] projections in the target
    R: torch.Tensor  # [N, 3, 3] host-to-target rotation of each row
    P_h: torch.Tensor  # [N, 3] points in their host's camera
    P_t: torch.Tensor  # [N, 3] points in the target's camera
    maps: Prepared
    K: torch.Tensor
    size: tuple[int, int]

    @cached_property
    def factors(self) -> _Factors:
        J_proj_R = projection_jacobian(self.P_t, self.K) @ self.R
        X_h = -J_proj_R @ twist_jacobian(self.P_h)
        X_eta = -(J_proj_R @ self.P_h[:, :, None])[..., 0]
        return _Factors(feature_gradients(self.uv, self.maps, self.size), X_h, pose_jacobian(self.P_t, self.K), X_eta)

    # The full Jacobians, which the solver never forms (the tests check them against finite differences).
    @property
    def J_h(self) -> torch.Tensor:
        return self.factors.J_uv @ self.factors.X_h

    @property
    def J_t(self) -> torch.Tensor:
        return self.factors.J_uv @ self.factors.X_t

    @property
    def J_eta(self) -> torch.Tensor:
        return (self.factors.J_uv @ self.factors.X_eta[..., None])[..., 0]


def _observe(
    window: list[WindowFrame],
    hosts: list[int],
    t: int,
    T: list[torch.Tensor],
    eta: list[torch.Tensor],
    level: int,
    K: torch.Tensor,
    size: tuple[int, int],
) -> _Observation:
    """Residuals (and, on demand, Jacobians) of the ``hosts``' points (log inverse depths ``eta[h]``) seen in
    keyframe ``t`` at one feature level, for world-to-camera poses ``T``; one lookup in t's maps for all hosts."""
    target = window[t]
    dtype = window[hosts[0]].rays.dtype
    rotations, shifts, points, segments, first = [], [], [], [], 0
    for h in hosts:
        T_th = (T[t] @ torch.linalg.inv(T[h])).to(dtype)
        P_h = window[h].rays * torch.exp(-eta[h])[:, None]
        rotations.append(T_th[:3, :3].expand(len(P_h), 3, 3))
        shifts.append(T_th[:3, 3].expand(len(P_h), 3))
        points.append(P_h)
        segments.append((h, first, first + len(P_h)))
        first += len(P_h)
    R, P_h = torch.cat(rotations), torch.cat(points)
    P_t = (R @ P_h[:, :, None])[..., 0] + torch.cat(shifts)
    uv, z = project(P_t, K)
    maps = target.maps[level]
    d = maps.dim
    sampled = sample(maps.values, uv, *size)
    r = sampled[:, :d] - torch.cat([window[h].refs[level] for h in hosts])
    w = torch.cat([window[h].confs[level] for h in hosts]) * sampled[:, d] * in_view(uv, z, size)
    return _Observation(segments, t, r, (r * r).sum(-1), w, uv, R, P_h, P_t, maps, K, size)


def _cost(observations: list[_Observation], c2: float, masks: list[torch.Tensor]) -> float:
    """Mean Cauchy cost over the observations' rows where ``masks`` hold, weighted by their confidences."""
    total = weight = 0.0
    for o, mask in zip(observations, masks):
        w = o.w * mask
        total += float((w * c2 * torch.log1p(o.s / c2)).sum())
        weight += float(w.sum())
    return total / max(weight, 1e-9)


def bundle_adjust(
    window: list[WindowFrame], K: torch.Tensor, size: tuple[int, int], config: WindowConfig, median_depths: list[float]
) -> tuple[bool, float]:
    """Adjust the free keyframes' poses and every keyframe's depth scale and shape in place.

    ``median_depths`` (per keyframe, scene units) size the largest correction accepted; a rejected adjustment
    leaves the window as it was. Returns whether the window was adjusted, and its shape exponent ``gamma``
    (1: the shapes it started from).
    """
    n_fixed = min(config.fixed, len(window))
    free = list(range(n_fixed, len(window)))
    if not free:
        return False, 1.0
    c2 = config.cauchy**2
    n_frames, n_pose = len(window), 6 * len(free)
    n = n_pose + n_frames + 1  # poses, log-scale offsets, the exponent
    slot = {k: 6 * i for i, k in enumerate(free)}
    T = [torch.tensor(f.w2c, dtype=torch.float64) for f in window]
    start = torch.tensor([float(f.eta.median()) for f in window], dtype=torch.float64)
    centred = [f.eta.double() - m for f, m in zip(window, start)]
    offsets, gamma = start.clone(), torch.tensor(1.0, dtype=torch.float64)
    stepped = False

    def depths(a: torch.Tensor, g: torch.Tensor) -> list[torch.Tensor]:
        return [(a[k] + g * centred[k]).to(f.eta.dtype) for k, f in enumerate(window)]

    def evaluate(T_, a, g, level):
        eta = depths(a, g)
        return [
            _observe(
                window, [h for h in range(n_frames) if h != t and (h in slot or t in slot)], t, T_, eta, level, K, size
            )
            for t in range(n_frames)
        ]

    def total_cost(obs, a, g, masks):
        pulls = config.scale_prior * float(((a - start) ** 2).mean()) + config.exponent_prior * float((g - 1) ** 2)
        return _cost(obs, c2, masks) + pulls

    n_levels = len(window[0].maps)
    for level in range(n_levels - config.levels, n_levels):
        lam = 1e-3
        obs = evaluate(T, offsets, gamma, level)
        data = None  # the data terms' normal equations at the current state; a rejected step leaves them
        for _ in range(config.iterations):
            if data is None:
                data = _normal_equations(obs, n, n_pose, slot, centred, c2)
            H, g_vec = data[0].clone(), data[1].clone()
            # The pulls (the scale pull is a mean over keyframes, as in the cost).
            scales = slice(n_pose, n_pose + n_frames)
            H[scales, scales] += config.scale_prior / n_frames * torch.eye(n_frames, dtype=torch.float64)
            g_vec[scales] += config.scale_prior / n_frames * (offsets - start)
            H[n - 1, n - 1] += config.exponent_prior
            g_vec[n - 1] += config.exponent_prior * (gamma - 1)
            damped = H + lam * torch.diag(torch.diagonal(H)) + 1e-12 * torch.eye(n, dtype=torch.float64)
            delta = -torch.linalg.solve(damped, g_vec)
            T_new = list(T)
            for k, i in slot.items():
                T_new[k] = se3_exp(delta[i : i + 6]) @ T[k]
            offsets_new, gamma_new = offsets + delta[scales], gamma + delta[n - 1]
            obs_new = evaluate(T_new, offsets_new, gamma_new, level)
            # Compare on the observations valid in both states, as the pair solver does.
            masks = [(a.w > 0) & (b.w > 0) for a, b in zip(obs, obs_new)]
            old, new = total_cost(obs, offsets, gamma, masks), total_cost(obs_new, offsets_new, gamma_new, masks)
            if new < old:
                T, offsets, gamma, obs, data = T_new, offsets_new, gamma_new, obs_new, None
                lam = max(lam * 0.1, 1e-6)
                stepped = True
                if old - new < config.tolerance * old:
                    break
            else:
                lam *= 10.0
                if lam > 1e4:
                    break
    poses = [orthonormalize(T[k].numpy()) if k in slot else f.w2c for k, f in enumerate(window)]
    if stepped and any(
        _too_far(pose @ invert_pose(f.w2c), depth, config) for pose, f, depth in zip(poses, window, median_depths)
    ):
        return False, float(gamma)
    for f, pose, eta in zip(window, poses, depths(offsets, gamma)):
        f.w2c, f.eta = pose, eta
    return stepped, float(gamma)


def _normal_equations(
    obs: list[_Observation], n: int, n_pose: int, slot: dict[int, int], centred: list[torch.Tensor], c2: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The data terms' ``H [n, n]`` and ``g [n]`` (poses of the free keyframes at ``slot``, then one log-scale
    offset per keyframe from ``n_pose``, then the exponent), with Cauchy weights, normalised by the total weight.

    Each row's pixel Jacobian is placed in the columns it touches (its host's and its target's free poses, its
    host's offset, the exponent; zero elsewhere), and one factored product covers every row: the system is so
    small that a product per host-target pair cost more in per-call overhead than in arithmetic.
    """
    norm = max(sum(float(o.w.sum()) for o in obs), 1e-9)
    pixel_jacobians = []
    for o in obs:
        f = o.factors
        X = torch.zeros(len(o.r), 2, n, dtype=torch.float64)
        if o.target in slot:
            X[..., slot[o.target] : slot[o.target] + 6] = f.X_t
        for h, first, end in o.hosts:
            rows = slice(first, end)
            if h in slot:
                X[rows, :, slot[h] : slot[h] + 6] = f.X_h[rows]
            X[rows, :, n_pose + h] = f.X_eta[rows]
            X[rows, :, n - 1] = f.X_eta[rows].double() * centred[h][:, None]
        pixel_jacobians.append(X)
    weights = torch.cat([o.w / (1 + o.s / c2) for o in obs]).double() / norm
    return normal_equations(
        weights,
        torch.cat([o.r for o in obs]).double(),
        torch.cat([o.factors.J_uv for o in obs]).double(),
        torch.cat(pixel_jacobians),
    )


def _too_far(correction: np.ndarray, median_depth: float, config: WindowConfig) -> bool:
    moved, turned = motion(correction)
    return turned > config.max_correction_deg or moved > config.max_correction_depth * median_depth
