"""The terms of the fitting loss (the paper's Eq. for L = l1 L_p + l2 L_d + ...)."""

from __future__ import annotations

import torch


def photometric_loss(rendered: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``L_p``: mean squared colour error."""
    return (rendered - target).square().mean()


def _normalise(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(D - t(D)) / s(D)`` per row, with ``t`` the masked mean and ``s`` the masked mean absolute deviation."""
    count = mask.sum(-1, keepdim=True).clamp_min(1)
    mean = (values * mask).sum(-1, keepdim=True) / count
    spread = ((values - mean).abs() * mask).sum(-1, keepdim=True) / count
    return (values - mean) / spread.clamp_min(1e-6)


def normalised_depth_loss(rendered_inv: torch.Tensor, prior_inv: torch.Tensor, mask: torch.Tensor, min_rays: int = 8) -> torch.Tensor:
    """``L_d = |D_hat* - D*|``: inverse depths normalised by mean and mean absolute deviation, per frame.

    Args:
        rendered_inv, prior_inv: ``[F, R]`` inverse depths of ``R`` rays from each of ``F`` frames. Each row is
            normalised on its own, which makes the loss blind to the prior's unknown per-frame scale and shift.
        mask: ``[F, R]`` rays where the prior is confident; rows with fewer than ``min_rays`` are left out.
    """
    mask = mask.float()
    rows = mask.sum(-1) >= min_rays
    if not rows.any():
        return rendered_inv.sum() * 0.0
    r, p, m = rendered_inv[rows], prior_inv[rows], mask[rows]
    diff = (_normalise(r, m) - _normalise(p, m)).abs() * m
    return diff.sum() / m.sum()
