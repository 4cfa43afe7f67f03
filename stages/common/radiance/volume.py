"""Volume rendering of a batch of rays through one field, with depth-guided sampling.

``C = sum_i T_i (1 - exp(-sigma_i delta_i)) c_i`` with ``T_i = prod_{j<i} exp(-sigma_j delta_j)``; depth
is composited the same way. Distances ``delta`` are in field units, so a field's density does not depend
on the scene's scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..device import cpu_computes_bf16
from . import vm_kernel
from .field import VMField
from .rays import camera_rays, pixel_grid, stratified_samples, surface_samples, unit_box_exit

# The uniform stratified samples reach at least this far (field units) even when the ray leaves the cube sooner:
# a camera at the cube's face (where a field closes, or beyond it) otherwise crowds its disparity-spaced samples
# against the lens, and the field renders its own last frames almost empty (docs/fit.md).
MIN_UNIFORM_REACH = 0.5
# Rays a whole-image render shades at once: larger chunks raise peak memory, not speed (benchmarks/results/scale.md).
RENDER_CHUNK = 2048
# A ray whose stratified samples already reach this opacity has its surface placed by the field's own depth.
PLACED_OPACITY = 0.5


@dataclass
class SamplingConfig:
    """How rays are sampled and shaded.

    Attributes:
        strat: stratified samples per ray (uniform, then linear in disparity).
        placed_strat: stratified samples on a ray whose surface is already placed, by the guide depth (the
            aligned, confident prior) or by the field's own depth where its stratified samples reach
            :data:`PLACED_OPACITY`: the surface samples carry the surface, fewer stratified ones the rest of the
            ray (docs/fit.md); 0 (or at least ``strat``) = ``strat``.
        surface: samples per ray drawn around the guide depth (the paper's depth-guided sampling); 0 = off.
        surface_sigma: their standard deviation, relative to the guide depth.
        near: nearest sample, in field units.
        far: farthest sample, in field units (contraction maps it close to the cube's face).
        weight_threshold: samples with a compositing weight below this are not shaded (TensoRF's app mask).
        bf16: run the shader MLP in bfloat16 on a CPU that computes it in hardware (float32 elsewhere).
    """

    strat: int = 48
    placed_strat: int = 16
    surface: int = 16
    surface_sigma: float = 0.1
    near: float = 0.02
    far: float = 1000.0
    weight_threshold: float = 1e-4
    bf16: bool = True


def composite(
    sigma: torch.Tensor, rgb: torch.Tensor | None, t: torch.Tensor, step_scale: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Alpha-composite samples ``[B, S]`` (``rgb [B, S, 3]``; None: black) at sorted depths ``t``.

    ``step_scale [B]`` converts a depth step into a distance in field units (``|d| / radius``). The last
    sample's interval is open-ended, so a ray that reaches it ends there. Without gradients, on the CPU, the
    fused kernel composites each ray in one pass; the torch code below is its reference.

    Returns:
        ``rgb [B, 3]``, ``depth [B]`` (z-depth, world units; unreached transmittance counts at the last
        sample), ``acc [B]`` (opacity reached before the last sample: 1 where the ray met a surface),
        ``weights [B, S]``.
    """
    if not torch.is_grad_enabled() and vm_kernel.fused_applies(sigma, t, step_scale, *([] if rgb is None else [rgb])):
        weights, colour, depth, acc = vm_kernel.fused_composite(sigma, rgb, t, step_scale)
        return {"rgb": colour, "depth": depth, "acc": acc, "weights": weights}
    if rgb is None:
        rgb = torch.zeros(*t.shape, 3, device=t.device)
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

    A ray whose surface is placed, by ``guide`` or by the density-only pass reaching :data:`PLACED_OPACITY`,
    takes ``spec.placed_strat`` stratified samples; the others take ``spec.strat``.

    Returns:
        :func:`composite`'s outputs, plus ``t [B, S]`` (rays with fewer samples are padded in front, at zero
        weight).
    """
    o_f = field.to_field(origins)
    d_f = dirs / field.radius
    near = torch.full_like(o_f[:, 0], spec.near * field.radius)
    far = spec.far * field.radius
    mid = unit_box_exit(o_f, d_f).clamp_min(MIN_UNIFORM_REACH * field.radius)
    t = stratified_samples(near, mid, far, spec.strat, training)
    step_scale = d_f.norm(dim=-1)
    if spec.surface == 0:
        return _shade(field, o_f, d_f, t, step_scale, spec, colour)
    centre = guide.clone() if guide is not None else torch.full_like(near, float("nan"))
    placed = ~torch.isnan(centre)
    if not placed.all():
        missing = ~placed
        centre[missing], placed[missing] = _field_depth(
            field, o_f[missing], d_f[missing], t[missing], step_scale[missing]
        )
    surface = surface_samples(centre, spec.surface_sigma, spec.surface, near, far, training)
    if not (0 < spec.placed_strat < spec.strat and placed.any()):
        return _shade(field, o_f, d_f, _sorted(t, surface), step_scale, spec, colour)
    t_placed = stratified_samples(near[placed], mid[placed], far, spec.placed_strat, training)
    out = _shade(field, o_f[placed], d_f[placed], _sorted(t_placed, surface[placed]), step_scale[placed], spec, colour)
    if placed.all():
        return out
    rest = ~placed
    rest_out = _shade(field, o_f[rest], d_f[rest], _sorted(t[rest], surface[rest]), step_scale[rest], spec, colour)
    return _merge([out, rest_out], [placed, rest])


def _sorted(*depths: torch.Tensor) -> torch.Tensor:
    return torch.sort(torch.cat(depths, -1), -1).values


def _merge(parts: list[dict[str, torch.Tensor]], rows: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    """Renders of disjoint ray subsets (``rows``: masks over the batch) back in batch order. Per-sample outputs
    of the subsets with fewer samples are padded in front (depth ``t``'s first, weight 0), where they change no
    sum, and the last sample stays each ray's open-ended one."""
    samples = max(part["t"].shape[1] for part in parts)
    batch = rows[0].shape[0]
    indices = [mask.nonzero()[:, 0] for mask in rows]
    merged: dict[str, torch.Tensor] = {}
    for name in parts[0]:
        per_sample = name in ("t", "weights")
        like = parts[0][name]
        out = like.new_zeros(batch, samples) if per_sample else like.new_zeros(batch, *like.shape[1:])
        for part, index in zip(parts, indices):
            value = part[name]
            if per_sample:
                pad = samples - value.shape[1]
                front = value[:, :1].expand(-1, pad) if name == "t" else value.new_zeros(value.shape[0], pad)
                value = torch.cat([front, value], -1)
            out = out.index_put((index,), value)
        merged[name] = out
    return merged


@torch.no_grad()
def _field_depth(
    field: VMField, o_f: torch.Tensor, d_f: torch.Tensor, t: torch.Tensor, step_scale: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Expected depth from density alone (no shading), the weights' normalised mean, or mid-ray if empty; and
    whether the ray meets a surface (opacity above :data:`PLACED_OPACITY`)."""
    sigma = field.ray_samples(o_f, d_f, t)[1]
    weights = composite(sigma, None, t, step_scale)["weights"][:, :-1]
    acc = weights.sum(-1)
    depth = (weights * t[:, :-1]).sum(-1) / acc.clamp_min(1e-6)
    return torch.where(acc > 0.1, depth, t[:, t.shape[1] // 2]), acc > PLACED_OPACITY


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
    coords, sigma = field.ray_samples(o_f, d_f, t)
    rgb = torch.zeros(batch * samples, 3, device=t.device)
    if colour:
        # Shade only samples whose weight can show; the weights come from density alone.
        with torch.no_grad():
            w = composite(sigma, None, t, step_scale)["weights"]
        visible = (w > spec.weight_threshold).reshape(-1).nonzero()[:, 0]
        if len(visible):
            viewdirs = torch.nn.functional.normalize(d_f, dim=-1)[visible // samples]
            bf16 = spec.bf16 and cpu_computes_bf16()
            rgb = rgb.index_put((visible,), field.radiance(coords[visible], viewdirs, bf16))
    return {**composite(sigma, rgb.reshape(batch, samples, 3), t, step_scale), "t": t}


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
