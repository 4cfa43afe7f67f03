"""Volume rendering of a batch of rays through one field, with depth-guided sampling.

``C = sum_i T_i (1 - exp(-sigma_i delta_i)) c_i`` with ``T_i = prod_{j<i} exp(-sigma_j delta_j)``; depth
is composited the same way. Distances ``delta`` are in field units, so a field's density does not depend
on the scene's scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .field import VMField
from .rays import camera_rays, pixel_grid, stratified_samples, surface_samples, unit_box_exit

# The uniform stratified samples reach at least this far (field units) even when the ray leaves the cube sooner:
# a camera at the cube's face (where a field closes, or beyond it) otherwise crowds its disparity-spaced samples
# against the lens, and the field renders its own last frames almost empty (docs/fit.md).
MIN_UNIFORM_REACH = 0.5
# Rays a whole-image render shades at once: larger chunks raise peak memory, not speed (benchmarks/results/scale.md).
RENDER_CHUNK = 2048


@dataclass
class SamplingConfig:
    """How rays are sampled and shaded.

    Attributes:
        strat: stratified samples per ray (uniform, then linear in disparity).
        surface: samples per ray drawn around the guide depth (the paper's depth-guided sampling); 0 = off.
        surface_sigma: their standard deviation, relative to the guide depth.
        near: nearest sample, in field units.
        far: farthest sample, in field units (contraction maps it close to the cube's face).
        weight_threshold: samples with a compositing weight below this are not shaded (TensoRF's app mask).
        bf16: run the shader MLP in bfloat16 on CPU.
    """

    strat: int = 48
    surface: int = 16
    surface_sigma: float = 0.1
    near: float = 0.02
    far: float = 1000.0
    weight_threshold: float = 1e-4
    bf16: bool = True


def composite(
    sigma: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, step_scale: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Alpha-composite samples ``[B, S]`` (``rgb [B, S, 3]``) at sorted depths ``t``.

    ``step_scale [B]`` converts a depth step into a distance in field units (``|d| / radius``). The last
    sample's interval is open-ended, so a ray that reaches it ends there.

    Returns:
        ``rgb [B, 3]``, ``depth [B]`` (z-depth, world units; unreached transmittance counts at the last
        sample), ``acc [B]`` (opacity reached before the last sample: 1 where the ray met a surface),
        ``weights [B, S]``.
    """
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], 1e10)], -1) * step_scale[:, None]
    alpha = 1 - torch.exp(-sigma * delta)
    transmittance = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1] + 1e-10], -1), -1)
    weights = alpha * transmittance
    acc = weights.sum(-1)
    return {
        "rgb": (weights[..., None] * rgb).sum(-2),
        "depth": (weights * t).sum(-1) + (1 - acc) * t[:, -1],
        "acc": weights[:, :-1].sum(-1),
        "weights": weights,
    }


def surface_depth(weights: torch.Tensor, t: torch.Tensor, min_opacity: float = 1e-4) -> torch.Tensor:
    """Expected z-depth of the surface a ray meets: the samples' depths ``t [B, S]`` averaged by their
    compositing ``weights`` (the open-ended last sample left out) and normalised by the opacity, as nerfstudio's
    expected depth; ``t``'s last depth where the ray meets nothing.

    :func:`composite`'s ``depth`` instead lets unreached transmittance count at the far bound, which suits the
    depth loss (it pulls a transparent ray towards opacity) but makes a depth map of a 98 %-opaque pixel
    tens of radii too deep.
    """
    w = weights[:, :-1]
    opacity = w.sum(-1)
    depth = (w * t[:, :-1]).sum(-1) / opacity.clamp_min(min_opacity)
    return torch.where(opacity > min_opacity, depth.clamp(t[:, 0], t[:, -1]), t[:, -1])


def render_rays(
    field: VMField,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    spec: SamplingConfig,
    guide: torch.Tensor | None = None,
    training: bool = False,
    colour: bool = True,
) -> dict[str, torch.Tensor]:
    """Render world rays ``[B, 3]`` (z-unit ``dirs``, see :mod:`.rays`) through ``field``.

    Args:
        guide: per-ray depth (world units) to centre the surface samples on: the aligned depth prior.
            Rays where it is NaN, and every ray when it is None, are guided by the field's own depth from a
            density-only pass over the stratified samples.
        training: jitter the stratified samples and draw the surface samples at random.
        colour: shade the samples; without, ``rgb`` is black and depth, opacity and weights are unchanged
            (they come from density alone).

    Returns:
        :func:`composite`'s outputs, plus ``t [B, S]``.
    """
    o_f = field.to_field(origins)
    d_f = dirs / field.radius
    near = torch.full_like(o_f[:, 0], spec.near * field.radius)
    far = spec.far * field.radius
    mid = unit_box_exit(o_f, d_f).clamp_min(MIN_UNIFORM_REACH * field.radius)
    t = stratified_samples(near, mid, far, spec.strat, training)
    step_scale = d_f.norm(dim=-1)
    if spec.surface > 0:
        centre = guide if guide is not None else torch.full_like(near, float("nan"))
        missing = torch.isnan(centre)
        if missing.any():
            centre = centre.clone()
            centre[missing] = _field_depth(field, o_f[missing], d_f[missing], t[missing], step_scale[missing])
        t = torch.sort(
            torch.cat([t, surface_samples(centre, spec.surface_sigma, spec.surface, near, far, training)], -1), -1
        ).values
    out = _shade(field, o_f, d_f, t, step_scale, spec, colour)
    out["t"] = t
    return out


@torch.no_grad()
def _field_depth(
    field: VMField, o_f: torch.Tensor, d_f: torch.Tensor, t: torch.Tensor, step_scale: torch.Tensor
) -> torch.Tensor:
    """Expected depth from density alone (no shading); the weights' normalised mean, or mid-ray if empty."""
    sigma = _density(field, _coords(field, o_f, d_f, t), t.shape)
    weights = composite(sigma, torch.zeros(*t.shape, 3, device=t.device), t, step_scale)["weights"][:, :-1]
    acc = weights.sum(-1)
    depth = (weights * t[:, :-1]).sum(-1) / acc.clamp_min(1e-6)
    return torch.where(acc > 0.1, depth, t[:, t.shape[1] // 2])


def _coords(field: VMField, o_f: torch.Tensor, d_f: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Factor coordinates ``[B*S, 3]`` of the samples at depths ``t [B, S]``."""
    return field.grid_coords(o_f[:, None, :] + t[..., None] * d_f[:, None, :]).reshape(-1, 3)


def _density(field: VMField, coords: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Density at ``coords``, zero in cells the occupancy mask rules out, reshaped to ``shape``."""
    occupied = field.occupied(coords)
    sigma = torch.zeros(coords.shape[0], device=coords.device)
    if occupied.any():
        sigma = sigma.masked_scatter(occupied, field.density(coords[occupied]))
    return sigma.reshape(shape)


def _shade(
    field: VMField,
    o_f: torch.Tensor,
    d_f: torch.Tensor,
    t: torch.Tensor,
    step_scale: torch.Tensor,
    spec: SamplingConfig,
    colour: bool,
) -> dict[str, torch.Tensor]:
    batch, samples = t.shape
    coords = _coords(field, o_f, d_f, t)
    sigma = _density(field, coords, t.shape)
    rgb = torch.zeros(batch * samples, 3, device=t.device)
    if colour:
        # Shade only samples whose weight can show; the weights come from density alone.
        with torch.no_grad():
            w = composite(sigma, rgb.reshape(batch, samples, 3), t, step_scale)["weights"]
        visible = (w > spec.weight_threshold).reshape(-1)
        if visible.any():
            viewdirs = torch.nn.functional.normalize(d_f, dim=-1)[:, None, :].expand(batch, samples, 3).reshape(-1, 3)
            rgb = rgb.masked_scatter(visible[:, None], field.radiance(coords[visible], viewdirs[visible], spec.bf16))
    return composite(sigma, rgb.reshape(batch, samples, 3), t, step_scale)


@torch.no_grad()
def render_image(
    field: VMField,
    intrinsics: torch.Tensor,
    c2w: torch.Tensor,
    width: int,
    height: int,
    spec: SamplingConfig,
    chunk: int = RENDER_CHUNK,
    colour: bool = True,
) -> dict[str, torch.Tensor]:
    """Render a whole ``height x width`` view of camera ``c2w [4, 4]``: ``rgb [H, W, 3]``, ``depth`` (the
    :func:`surface_depth`), ``acc [H, W]`` (``colour=False``: depth and opacity only, ``rgb`` black)."""
    uv = pixel_grid(width, height, device=c2w.device)
    parts: dict[str, list[torch.Tensor]] = {"rgb": [], "depth": [], "acc": []}
    for start in range(0, len(uv), chunk):
        sub = uv[start : start + chunk]
        origins, dirs = camera_rays(intrinsics, c2w.expand(len(sub), 4, 4), sub)
        out = render_rays(field, origins, dirs, spec, colour=colour)
        out["depth"] = surface_depth(out["weights"], out["t"])
        for name in parts:
            parts[name].append(out[name])
    return {name: torch.cat(values).reshape(height, width, -1).squeeze(-1) for name, values in parts.items()}
