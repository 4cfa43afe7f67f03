"""Camera rays and where to sample them.

Rays are parametrised by camera z-depth: ``x(t) = o + t d`` with ``d = R K^-1 [u, v, 1]``, so ``t`` of a
sample *is* its depth in the camera, in world units, and compares directly with a depth map. Pixel
centres sit at ``+0.5`` (docs/conventions.md).
"""

from __future__ import annotations

import math

import torch

from ..camera import backproject


def camera_rays(intrinsics: torch.Tensor, c2w: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and z-unit directions ``[B, 3]`` (world) of pixels ``uv [B, 2]`` seen by cameras ``c2w [B, 4, 4]``.

    ``intrinsics`` is ``fx, fy, cx, cy``; ``c2w`` is camera-to-world in OpenCV axes and may carry gradients.
    """
    d_cam = backproject(uv, torch.ones_like(uv[:, 0]), intrinsics)
    dirs = (c2w[:, :3, :3] @ d_cam[..., None])[..., 0]
    return c2w[:, :3, 3], dirs


def pixel_grid(width: int, height: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """Pixel centres ``[H*W, 2]`` (u, v), row-major."""
    v, u = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], -1).float() + 0.5


def unit_box_exit(origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """``t`` at which each ray leaves the cube ``|x|_inf <= 1`` (field frame); ``0`` if it starts outside and misses."""
    safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    far_face = torch.maximum((1 - origins) / safe, (-1 - origins) / safe)
    return far_face.amin(-1).clamp_min(0)


def stratified_samples(near: torch.Tensor, mid: torch.Tensor, far: float, count: int, jitter: bool) -> torch.Tensor:
    """``count`` sorted depths per ray: half uniform in ``[near, mid]``, half linear in disparity in ``[mid, far]``.

    Uniform where the field has full resolution, disparity-spaced where contraction squeezes space, as in
    mip-NeRF 360 and LocalRF. ``jitter`` draws one uniform offset per bin (training); else bin centres.
    """
    n_in = count // 2
    n_out = count - n_in
    batch = near.shape[0]
    device = near.device
    u_in = (torch.arange(n_in, device=device) + 0.5) / n_in
    u_out = (torch.arange(n_out, device=device) + 0.5) / n_out
    if jitter:
        u_in = u_in + (torch.rand(batch, n_in, device=device) - 0.5) / n_in
        u_out = u_out + (torch.rand(batch, n_out, device=device) - 0.5) / n_out
    else:
        u_in, u_out = u_in.expand(batch, n_in), u_out.expand(batch, n_out)
    mid = torch.maximum(mid, near * 1.01)
    t_in = near[:, None] + (mid - near)[:, None] * u_in
    inv_mid, inv_far = 1 / mid[:, None], 1 / far
    t_out = 1 / (inv_mid + (inv_far - inv_mid) * u_out)
    return torch.cat([t_in, t_out], -1)


def surface_samples(
    centre: torch.Tensor, relative_sigma: float, count: int, near: torch.Tensor, far: float, random: bool
) -> torch.Tensor:
    """``count`` depths per ray from ``N(centre, (relative_sigma * centre)^2)``: the depth-guided samples.

    ``random`` draws them (training); otherwise they sit at evenly spaced quantiles of the same Gaussian, so
    a rendering is deterministic.
    """
    if count == 0:
        return centre[:, None][:, :0]
    if random:
        z = torch.randn(centre.shape[0], count, device=centre.device)
    else:
        q = (torch.arange(count, device=centre.device) + 0.5) / count
        z = (math.sqrt(2) * torch.erfinv(2 * q - 1)).expand(centre.shape[0], count)
    t = centre[:, None] * (1 + relative_sigma * z)
    return torch.minimum(torch.maximum(t, near[:, None]), torch.full_like(t, far))
