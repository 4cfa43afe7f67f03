"""The terms of the fitting loss (the paper's Eq. for L = l1 L_p + l2 L_d + ...)."""

from __future__ import annotations

import math

import torch

from ..common.camera import backproject, in_front, project


def psnr_from_mse(mse: float) -> float:
    """PSNR in dB of colours in [0, 1] with mean squared error ``mse``."""
    return -10 * math.log10(max(mse, 1e-10))


def photometric_loss(rendered: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``L_p``: mean squared colour error."""
    return (rendered - target).square().mean()


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (values * mask).sum(-1, keepdim=True) / mask.sum(-1, keepdim=True).clamp_min(1)


def _normalise(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(D - t(D)) / s(D)`` per row, with ``t`` the masked mean and ``s`` the masked mean absolute deviation."""
    centred = values - _masked_mean(values, mask)
    return centred / _masked_mean(centred.abs(), mask).clamp_min(1e-6)


def normalised_depth_loss(
    rendered_inv: torch.Tensor, prior_inv: torch.Tensor, weight: torch.Tensor, shift: bool = True, min_rays: int = 8
) -> torch.Tensor:
    """``L_d = |D_hat* - D*|``: inverse depths normalised per frame.

    With ``shift`` (the paper's form, for affine-invariant network priors) each side is normalised by its mean
    and mean absolute deviation, which leaves the field's inverse depth free to take any per-frame shift. A
    prior known up to scale only (the geometric prior) must not grant that freedom, because a shift bends far
    depths most (docs/fit.md). Without ``shift`` each side is divided by its mean and the difference by the
    prior's relative spread, so the loss keeps the paper's units.

    Args:
        rendered_inv, prior_inv: ``[F, R]`` inverse depths of ``R`` rays from each of ``F`` frames. Each row is
            normalised on its own, which makes the loss blind to the prior's unknown per-frame scale (and shift).
        weight: ``[F, R]`` each ray's weight in [0, 1] (or a boolean mask of the rays to use); rows whose weights
            sum to less than ``min_rays`` are left out.
        shift: whether the prior's inverse depth has an unknown shift as well as an unknown scale.
    """
    weight = weight.float()
    rows = weight.sum(-1) >= min_rays
    if not rows.any():
        return rendered_inv.sum() * 0.0
    r, p, m = rendered_inv[rows], prior_inv[rows], weight[rows]
    if shift:
        diff = _normalise(r, m) - _normalise(p, m)
    else:
        r_rel = r / _masked_mean(r, m).clamp_min(1e-9)
        p_rel = p / _masked_mean(p, m).clamp_min(1e-9)
        diff = (r_rel - p_rel) / _masked_mean((p_rel - 1).abs(), m).clamp_min(1e-6)
    return (diff.abs() * m).sum() / m.sum()


def induced_flow_loss(
    K: torch.Tensor,
    uv: torch.Tensor,
    depth: torch.Tensor,
    a_to_b: torch.Tensor,
    flow: torch.Tensor,
    valid: torch.Tensor,
    scale: float,
    outlier: float = 0.05,
) -> torch.Tensor:
    """``L_fa`` / ``L_fb``: L1 between the flow that depth and relative pose induce and the measured flow.

    The induced flow of pixel ``p`` is ``pi(T_{a->b} pi^-1(p, D_hat)) - p``; the measured one is DIS flow.

    Args:
        K: intrinsics; uv: pixels ``[B, 2]`` of frame a; depth: rendered z-depth ``[B]``.
        a_to_b: ``[B, 4, 4]`` maps camera-a points to camera b (differentiable: the poses being refined).
        flow: measured flow ``[B, 2]``; valid: forward-backward consistent pixels ``[B]``.
        scale: pixels per unit of loss (the image's longer side, so the loss does not depend on resolution).
        outlier: residuals beyond this (in loss units) are dropped as outliers (occlusions, flow failures).
    """
    points = (a_to_b[:, :3, :3] @ backproject(uv, depth, K)[..., None])[..., 0] + a_to_b[:, :3, 3]
    residual = (project(points, K)[0] - (uv + flow)).abs().sum(-1) / scale
    keep = valid & in_front(points[:, 2]) & (residual.detach() < outlier)
    if not keep.any():
        return residual.sum() * 0.0
    return residual[keep].mean()


def fba_consistency_loss(
    K: torch.Tensor,
    points: torch.Tensor,
    refined: torch.Tensor,
    tracked: torch.Tensor,
    rotation_only: torch.Tensor | None = None,
    delta_px: float = 1.0,
) -> torch.Tensor:
    """``L_FBA``: the paper's sum over a frame's points of the Huber distance, in pixels, between their
    reprojections under the refined and the tracked relative pose; the mean over frame pairs.

    Args:
        K: intrinsics of the working resolution (the distances are in its pixels).
        points: ``[F, P, 3]`` points of frame k-1 (its back-projected aligned prior), per pair.
        refined: ``[F, 4, 4]`` the relative poses being optimised (camera k-1 to camera k).
        tracked: ``[F, 4, 4]`` the tracker's estimates of the same relative poses.
        rotation_only: ``[F]`` pairs whose tracked translation is a guess (the tracker measured the rotation
            alone): their points are taken at infinity, so only the rotations are compared.
        delta_px: Huber threshold, pixels.
    """
    refined_t, tracked_t = refined[:, :3, 3], tracked[:, :3, 3]
    if rotation_only is not None:
        points = torch.where(rotation_only[:, None, None], torch.nn.functional.normalize(points, dim=-1), points)
        keep_t = (~rotation_only).to(points.dtype)[:, None]
        refined_t, tracked_t = refined_t * keep_t, tracked_t * keep_t
    a = torch.einsum("fij,fpj->fpi", refined[:, :3, :3], points) + refined_t[:, None]
    b = torch.einsum("fij,fpj->fpi", tracked[:, :3, :3], points) + tracked_t[:, None]
    front = (in_front(a[..., 2]) & in_front(b[..., 2]))[..., None]
    # Points behind either camera are left out; they are moved in front first, so no gradient meets a 1/z blow-up.
    ahead = torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype, device=a.device)
    a, b = torch.where(front, a, ahead), torch.where(front, b, ahead)
    distance = (project(a, K)[0] - project(b, K)[0]).norm(dim=-1)
    huber = torch.where(distance < delta_px, 0.5 * distance.square() / delta_px, distance - 0.5 * delta_px)
    return (huber * front[..., 0]).sum(-1).mean()
