"""Windowed feature-metric bundle adjustment: keyframe poses, depth scales and the prior's shape, jointly.

Frame-to-frame tracking gives every new frame's points the depth of its own prior, brought to the
trajectory's scale by one fitted factor. A multi-view prior compresses depth (its optical flow is smoothed:
far too near, near too far; on the benchmark corridors the log parallax of DIS flow against the truth has a
slope of 0.90). The one fitted factor then passes the compression into the next frame's scale, link after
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
``J_a = J_eta``, ``J_gamma = J_eta (eta0_i - m_h)``. The system is small (6 per free keyframe, 1 per keyframe,
1), so each LM step solves it densely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..common.geometry import invert_pose, motion, orthonormalize
from ..common.lie_torch import hat, se3_exp
from .fba import Prepared, image_jacobians, project, sample


@dataclass
class WindowConfig:
    """Options of the windowed bundle adjustment.

    Attributes:
        keyframes: keyframes in the window (0 turns the adjustment off; see README, dpsr track).
        fixed: oldest keyframes of the window whose poses are held fixed (they hold the gauge: pose and scale).
        iterations: LM iterations per feature level.
        levels: feature levels used, counted from the finest (2: the two finest).
        cauchy: scale of the Cauchy robust cost, in feature-residual units.
        scale_prior: weight of the pull of each keyframe's log-scale offset towards its start.
        exponent_prior: weight of the pull of the window's shape exponent towards 1.
        tolerance: a level stops when a step lowers the cost by less than this share.
        max_correction_deg, max_correction_depth: an adjustment that moves a keyframe by more than this rotation
            (degrees) or this translation (x the keyframe's median depth) is rejected: that is farther than
            tracking can be off between two keyframes, and a fast turn's window, with short baselines, can slide
            into a wrong minimum of lower cost.
    """

    keyframes: int = 5
    fixed: int = 2
    iterations: int = 8
    levels: int = 2
    cauchy: float = 0.3
    scale_prior: float = 1e-6
    exponent_prior: float = 1e-3
    tolerance: float = 1e-3
    max_correction_deg: float = 2.0
    max_correction_depth: float = 0.05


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


@dataclass
class _Observation:
    host: int
    target: int
    r: torch.Tensor  # [N, D]
    J_h: torch.Tensor  # [N, D, 6]
    J_t: torch.Tensor  # [N, D, 6]
    J_eta: torch.Tensor  # [N, D]
    s: torch.Tensor  # [N] squared residual norm
    w: torch.Tensor  # [N] confidence x validity


def _observe(window: list[WindowFrame], h: int, t: int, T_h: torch.Tensor, T_t: torch.Tensor, eta: torch.Tensor,
             level: int, K: torch.Tensor, size: tuple[int, int]) -> _Observation:
    """Residuals and Jacobians of keyframe ``h``'s points (log inverse depths ``eta``) seen in keyframe ``t``
    at one feature level, for world-to-camera poses ``T_h`` and ``T_t``."""
    host, target = window[h], window[t]
    width, height = size
    T_th = (T_t @ torch.linalg.inv(T_h)).to(host.rays.dtype)
    R = T_th[:3, :3]
    P_h = host.rays * torch.exp(-eta)[:, None]
    P_t = P_h @ R.T + T_th[:3, 3]
    uv, z = project(P_t, K)
    valid = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] <= width) & (uv[:, 1] >= 0) & (uv[:, 1] <= height)
    maps = target.maps[level]
    d = maps.dim
    sampled = sample(maps.maps, uv, width, height)
    r = sampled[:, :d] - host.refs[level]
    J_uv, J_proj = image_jacobians(sampled, P_t, maps, K, size)
    G = J_uv @ J_proj  # [N, D, 3]
    eye = torch.eye(3, dtype=P_t.dtype).expand(len(P_t), 3, 3)
    J_t = G @ torch.cat([eye, -hat(P_t)], -1)
    GR = G @ R
    J_h = -GR @ torch.cat([eye, -hat(P_h)], -1)
    J_eta = -(GR @ P_h[:, :, None])[..., 0]
    w = host.confs[level] * sampled[:, 3 * d] * valid
    return _Observation(h, t, r, J_h, J_t, J_eta, (r * r).sum(-1), w)


def _cost(observations: list[_Observation], c2: float, masks: list[torch.Tensor]) -> float:
    """Mean Cauchy cost over the observations' rows where ``masks`` hold, weighted by their confidences."""
    total = weight = 0.0
    for o, mask in zip(observations, masks):
        w = o.w * mask
        total += float((w * c2 * torch.log1p(o.s / c2)).sum())
        weight += float(w.sum())
    return total / max(weight, 1e-9)


def bundle_adjust(window: list[WindowFrame], K: torch.Tensor, size: tuple[int, int], config: WindowConfig,
                  median_depths: list[float]) -> tuple[bool, float]:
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
        return [_observe(window, h, t, T_[h], T_[t], eta[h], level, K, size)
                for h in range(n_frames) for t in range(n_frames) if h != t and (h in slot or t in slot)]

    def total_cost(obs, a, g, masks):
        pulls = config.scale_prior * float(((a - start) ** 2).mean()) + config.exponent_prior * float((g - 1) ** 2)
        return _cost(obs, c2, masks) + pulls

    n_levels = len(window[0].maps)
    for level in range(n_levels - config.levels, n_levels):
        lam = 1e-3
        obs = evaluate(T, offsets, gamma, level)
        for _ in range(config.iterations):
            H = torch.zeros(n, n, dtype=torch.float64)
            g_vec = torch.zeros(n, dtype=torch.float64)
            norm = max(sum(float(o.w.sum()) for o in obs), 1e-9)
            for o in obs:
                rows, dim = o.r.shape
                J = torch.zeros(rows, dim, n, dtype=torch.float64)
                for x, J_x in ((o.host, o.J_h), (o.target, o.J_t)):
                    if x in slot:
                        J[..., slot[x]:slot[x] + 6] = J_x.double()
                J_eta = o.J_eta.double()
                J[..., n_pose + o.host] = J_eta
                J[..., n - 1] = J_eta * centred[o.host][:, None]
                weight = ((o.w / (1 + o.s / c2)).double() / norm)[:, None].expand(rows, dim).reshape(-1)
                J = J.reshape(rows * dim, n)
                H += J.T @ (J * weight[:, None])
                g_vec += J.T @ (weight * o.r.double().reshape(-1))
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
                T_new[k] = se3_exp(delta[i:i + 6]) @ T[k]
            offsets_new, gamma_new = offsets + delta[scales], gamma + delta[n - 1]
            obs_new = evaluate(T_new, offsets_new, gamma_new, level)
            # Compare on the observations valid in both states, as the pair solver does.
            masks = [(a.w > 0) & (b.w > 0) for a, b in zip(obs, obs_new)]
            old, new = total_cost(obs, offsets, gamma, masks), total_cost(obs_new, offsets_new, gamma_new, masks)
            if new < old:
                T, offsets, gamma, obs = T_new, offsets_new, gamma_new, obs_new
                lam = max(lam * 0.1, 1e-6)
                stepped = True
                if old - new < config.tolerance * old:
                    break
            else:
                lam *= 10.0
                if lam > 1e4:
                    break
    poses = [orthonormalize(T[k].numpy()) if k in slot else f.w2c for k, f in enumerate(window)]
    if stepped and any(_too_far(pose @ invert_pose(f.w2c), depth, config) for pose, f, depth in zip(poses, window, median_depths)):
        return False, float(gamma)
    for f, pose, eta in zip(window, poses, depths(offsets, gamma)):
        f.w2c, f.eta = pose, eta
    return stepped, float(gamma)


def _too_far(correction: np.ndarray, median_depth: float, config: WindowConfig) -> bool:
    moved, turned = motion(correction)
    return turned > config.max_correction_deg or moved > config.max_correction_depth * median_depth
