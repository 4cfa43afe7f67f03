"""SE(3) in torch for the code that optimises poses (same conventions as :mod:`stages.common.geometry`)."""

from __future__ import annotations

import torch

from .geometry import se3_exp as se3_exp_host


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrices, ``[..., 3] -> [..., 3, 3]``."""
    zero = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([zero, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], zero, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], zero], -1),
        ],
        -2,
    )


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twists ``(rho, omega)`` ``[..., 6]`` to ``[..., 4, 4]``; differentiable, Taylor-expanded near zero."""
    if xi.dim() == 1 and not xi.requires_grad:
        # One twist without a gradient (each LM step of the trackers): the same formulas in float64 on the host,
        # as two dozen torch ops on 3x3 matrices cost about 0.4 ms, mostly per-op overhead.
        return torch.from_numpy(se3_exp_host(xi.tolist())).to(dtype=xi.dtype, device=xi.device)
    rho, w = xi[..., :3], xi[..., 3:]
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]
    theta = torch.sqrt(theta2.clamp_min(1e-24))

    def series():  # near zero
        return 1 - theta2 / 6, 0.5 - theta2 / 24, 1 / 6 - theta2 / 120

    def closed():
        sin = torch.sin(theta)
        return (
            sin / theta,
            (1 - torch.cos(theta)) / theta2.clamp_min(1e-24),
            (theta - sin) / (theta2 * theta).clamp_min(1e-24),
        )

    if xi.dim() == 1:  # one twist with a gradient (training's unrolled LM): only the branch it needs
        a, b, c = series() if float(theta2.detach()) < 1e-8 else closed()
    else:
        small = theta2 < 1e-8
        a, b, c = (torch.where(small, s, f) for s, f in zip(series(), closed()))
    W = hat(w)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    WW = W @ W
    R = eye + a * W + b * WW
    V = eye + b * W + c * WW
    T = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = (V @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T
