"""Feature-metric alignment of two frames: Levenberg-Marquardt on SE(3), coarse to fine (PixLoc-style).

Points ``P`` of frame a (back-projected with its depth prior) are moved by the relative pose ``T`` (a -> b)
and looked up in frame b's features. The residual is ``r = F_b[pi(T P)] - F_a[p]``; its Jacobian is the
feature gradient x the projection Jacobian x the SE(3) generator, ``J = dF/du * du/dP' * [I | -[P']x]`` for
the left update ``T <- exp(delta) T``. Each step solves ``delta = -(H + lambda diag H)^-1 J^T W r`` with
``W`` = confidences x Cauchy weights; lambda adapts (down on success, up on failure) and iterations stop on
convergence. The same code, with a fixed number of always-accepted steps, is differentiable for training.

Without depth (``rotation_only``) the points are bearings ``P = (x, y, 1)`` and the pose a rotation: a
rotation moves a pixel by the homography ``K R K^-1`` whatever its depth, so the three rotational columns of
the same Jacobian solve it exactly, and no parallax is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..common.camera import pose_jacobian, project
from ..common.lie_torch import se3_exp
from .config import LMConfig
from .features import Level


@dataclass
class AlignResult:
    T: torch.Tensor  # [4, 4] a -> b
    cost: float  # finest level, at the end and at the start, over the points visible at both poses
    initial_cost: float
    iterations: int
    inlier_ratio: float
    per_level: list[torch.Tensor]  # T after each level (for the training loss)


def sample(maps: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear lookup of ``maps [C, h, w]`` at full-resolution pixel coordinates ``uv [N, 2]`` -> ``[N, C]``.

    Every level covers the whole image, so normalised coordinates are the same at every resolution.
    """
    grid = uv * uv.new_tensor([2.0 / width, 2.0 / height]) - 1
    return F.grid_sample(maps[None], grid[None, None], mode="bilinear", padding_mode="border", align_corners=False)[
        0, :, 0
    ].T


def gradients(features: torch.Tensor) -> torch.Tensor:
    """Central-difference x and y gradients of ``[D, h, w]`` features, stacked ``[2D, h, w]`` (level pixels)."""
    padded = F.pad(features[None], (1, 1, 1, 1), mode="replicate")[0]
    gx = (padded[:, 1:-1, 2:] - padded[:, 1:-1, :-2]) / 2
    gy = (padded[:, 2:, 1:-1] - padded[:, :-2, 1:-1]) / 2
    return torch.cat([gx, gy], 0)


@dataclass
class Prepared:
    """A level ready for lookups: the features and the confidence stacked ``[D + 1, h, w]`` (what a cost needs),
    and the features' x/y gradients ``[2D, h, w]`` (what a Jacobian needs: only where a step was accepted)."""

    values: torch.Tensor
    gradients: torch.Tensor
    dim: int


def prepare(levels: list[Level]) -> list[Prepared]:
    """Stack each level's maps once per frame (not once per LM step), channels last in memory: ``grid_sample``
    then reads each point's channels from one place (bit-identical, and 1.2-1.6x faster here)."""
    return [
        Prepared(
            _channels_last(torch.cat([level.features[0], level.confidence[0]], 0)),
            _channels_last(gradients(level.features[0])),
            level.features.shape[1],
        )
        for level in levels
    ]


def _channels_last(maps: torch.Tensor) -> torch.Tensor:
    """``[C, h, w]`` with the channels innermost in memory (same shape and values)."""
    return maps.permute(1, 2, 0).contiguous().permute(2, 0, 1)


def in_view(uv: torch.Tensor, z: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``[N]``: in front of the camera and inside the image (pixel coordinates within ``[0, w] x [0, h]``)."""
    return (z > 1e-3) & (uv >= 0).all(-1) & (uv <= uv.new_tensor(size)).all(-1)


def feature_gradients(uv: torch.Tensor, level: Prepared, size: tuple[int, int]) -> torch.Tensor:
    """The feature gradient ``dF/du [N, D, 2]`` of a level at full-resolution pixels ``uv``."""
    width, height = size
    d = level.dim
    h_l, w_l = level.values.shape[-2:]
    sampled = sample(level.gradients, uv, width, height)
    # Feature gradients are per level pixel; one full-resolution pixel is w_l / width level pixels.
    return torch.stack([sampled[:, :d] * (w_l / width), sampled[:, d:] * (h_l / height)], -1)


def normal_equations(
    weight: torch.Tensor, r: torch.Tensor, J_uv: torch.Tensor, J_geo: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``H = sum_n w_n J_n^T J_n`` and ``g = sum_n w_n J_n^T r_n`` for ``J_n = J_uv_n J_geo_n``, without forming J.

    ``J_uv [N, D, 2]`` is the feature gradient, ``J_geo [N, 2, k]`` the pixel's Jacobian w.r.t. the k parameters.
    Since ``J_n^T J_n = J_geo_n^T (J_uv_n^T J_uv_n) J_geo_n``, each point reduces its D feature channels to a 2x2
    matrix and a 2-vector first: the cost no longer scales with D x k.
    """
    gx, gy = J_uv[..., 0], J_uv[..., 1]
    mxx, mxy, myy = (weight * (gx * gx).sum(-1)), (weight * (gx * gy).sum(-1)), (weight * (gy * gy).sum(-1))
    bx, by = weight * (gx * r).sum(-1), weight * (gy * r).sum(-1)
    u, v = J_geo[:, 0], J_geo[:, 1]  # [N, k]
    H = u.T @ (mxx[:, None] * u + mxy[:, None] * v) + v.T @ (mxy[:, None] * u + myy[:, None] * v)
    g = u.T @ bx + v.T @ by
    return H, g


@dataclass
class Lookup:
    """A pose's residuals at one level: what the cost needs, and what the Jacobian needs (built on demand)."""

    moved: torch.Tensor  # [N, 3] points in b's camera
    uv: torch.Tensor  # [N, 2] their projections (pixels)
    r: torch.Tensor  # [N, D]
    conf: torch.Tensor  # [N] b's confidence there
    valid: torch.Tensor  # [N] in front of b and inside its image

    def factors(self, level: Prepared, K: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """The Jacobian w.r.t. a left twist as its two factors: feature gradient ``[N, D, 2]`` and pixel Jacobian
        ``[N, 2, 6]``."""
        return feature_gradients(self.uv, level, size), pose_jacobian(self.moved, K)


def look_up(
    T: torch.Tensor, points: torch.Tensor, ref: torch.Tensor, level: Prepared, K: torch.Tensor, size: tuple[int, int]
) -> Lookup:
    """Points of a (reference features ``ref``) moved by ``T`` and looked up in one of b's levels."""
    moved = points @ T[:3, :3].T + T[:3, 3]
    uv, z = project(moved, K)
    d = level.dim
    sampled = sample(level.values, uv, *size)
    return Lookup(moved, uv, sampled[:, :d] - ref, sampled[:, d], in_view(uv, z, size))


def residuals_and_jacobian(
    T: torch.Tensor, points: torch.Tensor, ref: torch.Tensor, level: Prepared, K: torch.Tensor, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Residuals ``[N, D]``, the full Jacobians ``[N, D, 6]`` w.r.t. a left twist, confidences ``[N]`` and
    validity ``[N]`` (the reference the solver's factored normal equations are checked against)."""
    found = look_up(T, points, ref, level, K, size)
    J_uv, J_geo = found.factors(level, K, size)
    return found.r, J_uv @ J_geo, found.conf, found.valid


def align(
    points: torch.Tensor,
    refs: list[torch.Tensor],
    ref_conf: list[torch.Tensor],
    levels: list[Prepared],
    K: torch.Tensor,
    size: tuple[int, int],
    T_init: torch.Tensor,
    config: LMConfig,
    differentiable: bool = False,
    rotation_only: bool = False,
) -> AlignResult:
    """Align points of frame a (with their features ``refs`` per level) to frame b's prepared ``levels``,
    coarse to fine. With ``rotation_only``, ``points`` are bearings (z = 1), ``T_init`` a rotation (its
    translation is ignored) and only the rotation is solved."""
    if rotation_only:
        T_init = T_init.clone()
        T_init[:3, 3] = 0
    dof = slice(3, 6) if rotation_only else slice(0, 6)
    T = T_init
    c2 = config.cauchy**2
    per_level, total_iters = [], 0
    # The start pose's finest-level residuals, so that the final cost can say whether the solve helped.
    start = look_up(T_init, points, refs[-1], levels[-1], K, size)
    for level, ref, conf_a, iters in zip(levels, refs, ref_conf, config.iterations):
        lam = config.lambda_init

        def evaluate(T_: torch.Tensor):
            # A trial pose needs only its cost; its Jacobian is built if the step is accepted.
            found = look_up(T_, points, ref, level, K, size)  # noqa: B023 (called within this iteration only)
            return found, (found.r * found.r).sum(-1), conf_a * found.conf * found.valid  # noqa: B023

        def cost_of(s: torch.Tensor, w: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
            return robust_cost(s, w * mask, c2)

        found, s, w = evaluate(T)
        normal = None  # the normal equations at T; a rejected step leaves them as they are
        for _ in range(iters):
            if normal is None:
                normal = normal_equations(w / (1 + s / c2), found.r, *found.factors(level, K, size))
            H, g = normal[0][dof, dof], normal[1][dof]
            damped = H + lam * torch.diag(torch.diagonal(H)) + 1e-9 * torch.eye(len(g), dtype=H.dtype)
            delta = -torch.linalg.solve(damped, g)
            T_new = se3_exp(torch.cat([delta.new_zeros(3), delta]) if rotation_only else delta) @ T
            total_iters += 1
            if differentiable:
                T = T_new
                found, s, w = evaluate(T)
                normal = None
                continue
            found_n, s_n, w_n = evaluate(T_new)
            # Compare on the points visible in both poses: points crossing the border must not bias the step.
            both = found.valid & found_n.valid
            if cost_of(s_n, w_n, both) < cost_of(s, w, both):
                T, found, s, w, normal = T_new, found_n, s_n, w_n, None
                lam = max(lam * 0.1, 1e-6)
            else:
                lam = max(lam * 10.0, config.lambda_reject)
                if lam > 1e4:
                    break
            if float(delta.norm()) < config.tolerance:
                break
        per_level.append(T)
    # Start and end are compared on the points visible in both: a pose that moves points out of view must not
    # look cheaper for averaging over fewer of them.
    both = found.valid & start.valid
    initial_cost = float(robust_cost((start.r * start.r).sum(-1), ref_conf[-1] * start.conf * both, c2).detach())
    cost = float(robust_cost(s, w * both, c2).detach())
    inliers = float(((s < c2) & found.valid).float().mean().detach())
    return AlignResult(T, cost, initial_cost, total_iters, inliers, per_level)


def robust_cost(squared: torch.Tensor, weight: torch.Tensor, c2: float) -> torch.Tensor:
    """The weighted mean Cauchy cost ``c^2 log(1 + s / c^2)`` of squared residual norms ``s``."""
    return (weight * c2 * torch.log1p(squared / c2)).sum() / weight.sum().clamp_min(1e-9)


def shared_costs(
    points: torch.Tensor,
    ref: torch.Tensor,
    ref_conf: torch.Tensor,
    level: Prepared,
    K: torch.Tensor,
    size: tuple[int, int],
    poses: list[torch.Tensor],
    cauchy: float,
) -> torch.Tensor:
    """The robust cost of each pose at one level, over the points that every pose keeps in view: poses that
    come from different starts can then be ranked on the same residuals."""
    found = [look_up(T, points, ref, level, K, size) for T in poses]
    shared = torch.stack([f.valid for f in found]).all(0)
    return torch.stack([robust_cost((f.r * f.r).sum(-1), ref_conf * f.conf * shared, cauchy**2) for f in found])


def select_points(image: np.ndarray, valid: np.ndarray, count: int) -> np.ndarray:
    """Up to ``count`` well-spread, gradient-rich pixels where ``valid`` holds: the strongest gradient in each
    cell of a grid, strongest cells first. Returns integer pixel indices ``[M, 2]`` as (row, col)."""
    gray = image.mean(-1) if image.ndim == 3 else image
    gy, gx = np.gradient(gray.astype(np.float32))
    magnitude = np.hypot(gx, gy)
    magnitude[~valid] = 0
    h, w = gray.shape
    cell = max(2, int(np.sqrt(h * w / (1.5 * count))))
    hc, wc = h // cell, w // cell
    blocks = magnitude[: hc * cell, : wc * cell].reshape(hc, cell, wc, cell).transpose(0, 2, 1, 3).reshape(hc, wc, -1)
    best = blocks.argmax(-1)
    strength = blocks.max(-1)
    rows = (np.arange(hc)[:, None] * cell + best // cell).ravel()
    cols = (np.arange(wc)[None, :] * cell + best % cell).ravel()
    strength = strength.ravel()
    order = np.argsort(-strength)
    order = order[strength[order] > 1e-3][:count]
    return np.stack([rows[order], cols[order]], -1)
