"""Windowed feature-metric bundle adjustment: keyframe poses and point depths, jointly, over a sliding window.

Frame-to-frame tracking gives every new frame's points the depth of its own prior, brought to the
trajectory's scale by one fitted factor. A prior whose shape is wrong (a multi-view prior compresses depth:
far too near, near too far) then passes its error into the next frame's scale, link after link, and the
trajectory's scale drifts. Here the depths become variables: each window keyframe's points, back-projected
with log inverse depth ``eta`` (``P = ray * exp(-eta)``), are aligned into every other window keyframe, and
the free keyframes' poses and all the points' depths minimise the summed feature residuals. The oldest
``fixed`` keyframes hold the gauge (pose and scale), so the scale reaches new keyframes through
triangulation across the window instead of through the prior's shape.

Each step solves the damped normal equations by the Schur complement on the depths (each depth's block is
1x1): ``S = H_pp - H_pd H_dd^-1 H_dp``. A weak prior ``mu (eta - eta_0)^2`` keeps depths that no baseline
constrains (points near the direction of travel) where the depth prior put them.

Jacobians for a point hosted in keyframe h, seen in keyframe t (poses world-to-camera, left updates
``T <- exp(delta) T``; ``P_t = R_th P_h + t_th``; ``G = dF/du du/dP_t``):
``J_t = G [I | -[P_t]x]``, ``J_h = -G R_th [I | -[P_h]x]``, ``J_eta = -G R_th P_h``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..common.geometry import orthonormalize
from ..common.lie_torch import hat, se3_exp
from .fba import Prepared, image_jacobians, project, sample


@dataclass
class WindowConfig:
    """Options of the windowed bundle adjustment.

    Attributes:
        keyframes: keyframes in the window (0, the default, turns the adjustment off; see README, dpsr track).
        fixed: oldest keyframes of the window held fixed (they hold the gauge: pose and scale).
        iterations: LM iterations per feature level.
        levels: feature levels used, counted from the finest (2: the two finest).
        cauchy: scale of the Cauchy robust cost, in feature-residual units.
        depth_prior: weight ``mu`` of the pull of each point's log inverse depth towards its start.
        tolerance: a level stops when a step lowers the cost by less than this share.
    """

    keyframes: int = 0
    fixed: int = 2
    iterations: int = 8
    levels: int = 2
    cauchy: float = 0.3
    depth_prior: float = 1e-3
    tolerance: float = 1e-3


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


def bundle_adjust(window: list[WindowFrame], K: torch.Tensor, size: tuple[int, int], config: WindowConfig) -> bool:
    """Adjust the free keyframes' poses and every point's depth in place; returns whether any step was taken."""
    n_fixed = min(config.fixed, len(window))
    free = list(range(n_fixed, len(window)))
    if not free:
        return False
    c2 = config.cauchy**2
    counts = [len(f.eta) for f in window]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    n_points, n_pose = int(offsets[-1]), 6 * len(free)
    slot = {k: 6 * i for i, k in enumerate(free)}
    T = [torch.tensor(f.w2c, dtype=torch.float64) for f in window]
    eta = [f.eta.clone() for f in window]
    eta0 = torch.cat(eta).double()
    mu = config.depth_prior
    n_levels = len(window[0].maps)
    stepped = False

    def evaluate(T_, eta_, level):
        obs = []
        for h in range(len(window)):
            for t in range(len(window)):
                if h != t and (h in slot or t in slot):
                    obs.append(_observe(window, h, t, T_[h], T_[t], eta_[h], level, K, size))
        return obs

    def total_cost(obs, eta_, masks):
        prior = mu * float(((torch.cat(eta_).double() - eta0) ** 2).mean())
        return _cost(obs, c2, masks) + prior

    for level in range(n_levels - config.levels, n_levels):
        lam = 1e-3
        obs = evaluate(T, eta, level)
        for _ in range(config.iterations):
            H_pp = torch.zeros(n_pose, n_pose, dtype=torch.float64)
            H_pd = torch.zeros(n_pose, n_points, dtype=torch.float64)
            H_dd = torch.zeros(n_points, dtype=torch.float64)
            g_p = torch.zeros(n_pose, dtype=torch.float64)
            g_d = torch.zeros(n_points, dtype=torch.float64)
            norm = sum(float(o.w.sum()) for o in obs)
            for o in obs:
                wr = (o.w / (1 + o.s / c2)).double() / max(norm, 1e-9)
                r, Je = o.r.double(), o.J_eta.double()
                wJe = Je * wr[:, None]
                points = slice(int(offsets[o.host]), int(offsets[o.host + 1]))
                H_dd[points] += (wJe * Je).sum(1)
                g_d[points] += (wJe * r).sum(1)
                blocks = [(slot[x], J.double()) for x, J in ((o.host, o.J_h), (o.target, o.J_t)) if x in slot]
                for i, Ji in blocks:
                    wJi = Ji * wr[:, None, None]
                    g_p[i:i + 6] += wJi.reshape(-1, 6).T @ r.reshape(-1)
                    H_pd[i:i + 6, points] += (wJi * Je[..., None]).sum(1).T
                    for j, Jj in blocks:
                        H_pp[i:i + 6, j:j + 6] += wJi.reshape(-1, 6).T @ Jj.reshape(-1, 6)
            # The depth prior, per point (mean over points, as in the cost).
            eta_all = torch.cat(eta).double()
            H_dd += mu / n_points
            g_d += mu / n_points * (eta_all - eta0)
            D = H_dd * (1 + lam) + 1e-12
            S = H_pp + lam * torch.diag(torch.diagonal(H_pp)) - (H_pd / D) @ H_pd.T + 1e-12 * torch.eye(n_pose, dtype=torch.float64)
            delta_p = -torch.linalg.solve(S, g_p - H_pd @ (g_d / D))
            delta_d = -(g_d + H_pd.T @ delta_p) / D
            T_new = list(T)
            for k, i in slot.items():
                T_new[k] = se3_exp(delta_p[i:i + 6]) @ T[k]
            eta_new = [e + delta_d[offsets[k]:offsets[k + 1]].to(e.dtype) for k, e in enumerate(eta)]
            obs_new = evaluate(T_new, eta_new, level)
            # Compare on the observations valid in both states, as the pair solver does.
            masks = [(a.w > 0) & (b.w > 0) for a, b in zip(obs, obs_new)]
            old, new = total_cost(obs, eta, masks), total_cost(obs_new, eta_new, masks)
            if new < old:
                T, eta, obs = T_new, eta_new, obs_new
                lam = max(lam * 0.1, 1e-6)
                stepped = True
                if old - new < config.tolerance * old:
                    break
            else:
                lam *= 10.0
                if lam > 1e4:
                    break
    for k, f in enumerate(window):
        f.w2c = orthonormalize(T[k].numpy()) if k in slot else f.w2c
        f.eta = eta[k]
    return stepped
