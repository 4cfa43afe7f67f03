"""The local radiance field: a TensoRF vector-matrix (VM) decomposition in a contracted space.

A field lives in its own frame: ``x_field = (x_world - centre) / radius``. Space is contracted so the
whole unbounded surroundings fit in ``[-2, 2]^3`` (:func:`contract`), and the factors cover that cube.

Per rank ``r`` and plane pair ``m``, a plane ``P_m[r]`` over two axes times a line ``L_m[r]`` along the
third gives the feature ``sum_r P_m[r](a, b) * L_m[r](c)``: ``O(n^2)`` memory instead of ``O(n^3)``. The
planes of one kind are one stacked ``[3, R, n, n]`` tensor (channels-last). :func:`vm_features` samples them
with one ``grid_sample`` call for all three pairs (the reference; :func:`vm_features_separate` is TensoRF's
one call per plane); on the CPU the field uses the fused kernel of :mod:`.vm_kernel` instead.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import h5py
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import vm_kernel

# Plane pair m spans axes PLANE_AXES[m]; its line runs along LINE_AXIS[m] (TensoRF's matMode / vecMode).
PLANE_AXES = ((0, 1), (0, 2), (1, 2))
LINE_AXIS = (2, 1, 0)

MLP_ROWS = 1024  # the shader's bfloat16 batches are padded to a multiple of this many samples


def contract(x: torch.Tensor) -> torch.Tensor:
    """Scene contraction (L-inf): identity inside the unit cube, ``(2 - 1/|x|) x/|x|`` outside; lands in [-2, 2]^3."""
    norm = x.abs().amax(-1, keepdim=True).clamp_min(1e-9)
    return torch.where(norm <= 1, x, (2 - 1 / norm) * x / norm)


@dataclass
class FieldConfig:
    """Shape of a field; stored with it so a reader can rebuild it.

    Attributes:
        density_rank: VM rank of the density tensor (per plane pair).
        app_rank: VM rank of the appearance tensor (per plane pair).
        app_dim: width of the basis output that feeds the shader.
        hidden: hidden width of the shader MLP.
        view_pe: frequencies of the view-direction encoding.
        feature_pe: frequencies of the feature encoding.
        density_shift: added before softplus, so a fresh field is nearly empty.
        density_scale: scales softplus output (density per field unit).
    """

    density_rank: int = 8
    app_rank: int = 24
    app_dim: int = 27
    hidden: int = 64
    view_pe: int = 2
    feature_pe: int = 2
    density_shift: float = -10.0
    density_scale: float = 25.0


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """``[sin(2^k x), cos(2^k x)]`` for ``k < frequencies``, flattened per point (the reference of the shader's
    one-buffer encoding, :class:`_EncodedInputs`)."""
    if frequencies == 0:
        return x[..., :0]
    scales = 2.0 ** torch.arange(frequencies, device=x.device, dtype=x.dtype)
    angles = (x[..., None] * scales).flatten(-2)
    return torch.cat([torch.sin(angles), torch.cos(angles)], -1)


def _plane_and_line_grids(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``coords [N, 3]`` in [-1, 1] -> sampling grids ``[3, N, 1, 2]`` for the stacked planes and lines."""
    plane = torch.stack([coords[:, list(axes)] for axes in PLANE_AXES])
    line_c = torch.stack([coords[:, axis] for axis in LINE_AXIS])
    line = torch.stack([torch.zeros_like(line_c), line_c], -1)
    return plane[:, :, None, :], line[:, :, None, :]


def vm_features(planes: torch.Tensor, lines: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Per-pair, per-rank VM products ``[3, R, N]`` at ``coords [N, 3]`` (in [-1, 1]), from stacked factors."""
    plane_grid, line_grid = _plane_and_line_grids(coords)
    on_planes = F.grid_sample(planes, plane_grid.to(planes.dtype), mode="bilinear", align_corners=True)[..., 0]
    on_lines = F.grid_sample(lines, line_grid.to(lines.dtype), mode="bilinear", align_corners=True)[..., 0]
    return on_planes * on_lines


def vm_features_separate(planes: torch.Tensor, lines: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Reference for :func:`vm_features`: TensoRF's layout, one ``grid_sample`` call per plane and per line."""
    out = []
    for m, (axes, axis) in enumerate(zip(PLANE_AXES, LINE_AXIS)):
        pg = coords[:, list(axes)].reshape(1, -1, 1, 2)
        lg = torch.stack([torch.zeros_like(coords[:, axis]), coords[:, axis]], -1).reshape(1, -1, 1, 2)
        on_plane = F.grid_sample(planes[m : m + 1].contiguous(), pg, mode="bilinear", align_corners=True)[0, :, :, 0]
        on_line = F.grid_sample(lines[m : m + 1].contiguous(), lg, mode="bilinear", align_corners=True)[0, :, :, 0]
        out.append(on_plane * on_line)
    return torch.stack(out)


def dense_volume(planes: torch.Tensor, lines: torch.Tensor) -> torch.Tensor:
    """The full ``[C, n, n, n]`` grid (indexed z, y, x) the factors stand for: sum over pairs of plane x line.

    Only for tests and small grids; the field never builds it. ``C`` is the rank (summed over pairs).
    """
    p0, p1, p2 = planes[0], planes[1], planes[2]  # [R, rows, cols]: (y, x), (z, x), (z, y)
    l0, l1, l2 = lines[0, ..., 0], lines[1, ..., 0], lines[2, ..., 0]  # along z, y, x
    return (
        torch.einsum("ryx,rz->rzyx", p0, l0)
        + torch.einsum("rzx,ry->rzyx", p1, l1)
        + torch.einsum("rzy,rx->rzyx", p2, l2)
    )


def _init_factors(
    rank: int, n: int, scale: float, generator: torch.Generator | None
) -> tuple[nn.Parameter, nn.Parameter]:
    planes = scale * torch.randn(3, rank, n, n, generator=generator)
    lines = scale * torch.randn(3, rank, n, 1, generator=generator)
    return nn.Parameter(planes.contiguous(memory_format=torch.channels_last)), nn.Parameter(lines)


class Shader(nn.Module):
    """TensoRF's feature shader: basis features, their encoding and the view direction's, through an MLP."""

    def __init__(self, spec: FieldConfig) -> None:
        super().__init__()
        self.spec = spec
        width = spec.app_dim * (1 + 2 * spec.feature_pe) + 3 * (1 + 2 * spec.view_pe)
        self.mlp = nn.Sequential(
            nn.Linear(width, spec.hidden),
            nn.ReLU(True),
            nn.Linear(spec.hidden, spec.hidden),
            nn.ReLU(True),
            nn.Linear(spec.hidden, 3),
        )
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, features: torch.Tensor, viewdirs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        in_bf16 = self.runs_in_bf16(features, bf16)
        x = self._encode(features, viewdirs, in_bf16, self.padded_rows(len(features), in_bf16))
        return self.shade_encoded(x, len(features), in_bf16)

    @staticmethod
    def runs_in_bf16(features: torch.Tensor, bf16: bool) -> bool:
        return bf16 and features.device.type == "cpu"

    @staticmethod
    def padded_rows(points: int, bf16: bool) -> int:
        """Rows of the MLP's input: oneDNN compiles a bfloat16 matmul for each new shape, which costs more than the
        product itself when every batch shades a different number of samples; a multiple of MLP_ROWS reuses them."""
        return -(-points // MLP_ROWS) * MLP_ROWS if bf16 else points

    def shade_encoded(self, x: torch.Tensor, points: int, bf16: bool) -> torch.Tensor:
        """RGB of the first ``points`` rows of an encoded input ``x`` (:meth:`_encode`'s)."""
        if not bf16:
            return torch.sigmoid(self.mlp(x))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return torch.sigmoid(self.mlp(x)[:points].float())

    def _encode(self, features: torch.Tensor, viewdirs: torch.Tensor, bf16: bool, rows: int) -> torch.Tensor:
        """The MLP's input, written once, straight in its precision (the cast autocast would make), zero-padded
        to ``rows``."""
        frequencies = (self.spec.feature_pe, self.spec.view_pe)
        if vm_kernel.fused_applies(features, viewdirs):
            return vm_kernel.fused_encoding(features, viewdirs, *frequencies, bf16, rows)
        x = _EncodedInputs.apply(features, viewdirs, *frequencies, torch.bfloat16 if bf16 else None)
        return F.pad(x, (0, 0, 0, rows - len(features))) if rows > len(features) else x


class _EncodedInputs(torch.autograd.Function):
    """``cat([a, positional_encoding(a), b, positional_encoding(b)])`` in one buffer, optionally cast.

    Equal to the concatenation, value for value and in its gradient, with fewer passes over memory: the
    backward reads ``sin`` and ``cos`` back from the saved output instead of recomputing them.
    """

    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor, a_pe: int, b_pe: int, dtype: torch.dtype | None):
        n = a.shape[0]
        layout = [(a.shape[1], a_pe), (b.shape[1], b_pe)]
        out = torch.empty(n, sum(c * (1 + 2 * f) for c, f in layout), dtype=a.dtype, device=a.device)
        col = 0
        for x, (c, f) in zip((a, b), layout):
            out[:, col : col + c] = x
            if f:
                angles = x[..., None] * 2.0 ** torch.arange(f, device=x.device, dtype=x.dtype)
                torch.sin(angles, out=out[:, col + c : col + c + c * f].view(n, c, f))
                torch.cos(angles, out=out[:, col + c + c * f : col + c + 2 * c * f].view(n, c, f))
            col += c * (1 + 2 * f)
        ctx.save_for_backward(out)
        ctx.layout = layout
        return out if dtype is None else out.to(dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (out,) = ctx.saved_tensors
        grad = grad.to(out.dtype)
        n = out.shape[0]
        grads, col = [], 0
        for c, f in ctx.layout:
            g = grad[:, col : col + c]
            if f:
                sines = out[:, col + c : col + c + c * f].view(n, c, f)
                cosines = out[:, col + c + c * f : col + c + 2 * c * f].view(n, c, f)
                to_sines = grad[:, col + c : col + c + c * f].view(n, c, f)
                to_cosines = grad[:, col + c + c * f : col + c + 2 * c * f].view(n, c, f)
                scales = 2.0 ** torch.arange(f, device=out.device, dtype=out.dtype)
                g = g + ((to_sines * cosines - to_cosines * sines) * scales).sum(-1)
            grads.append(g)
            col += c * (1 + 2 * f)
        return grads[0], grads[1], None, None, None


class VMField(nn.Module):
    """A VM-decomposed radiance field over the contracted cube ``[-2, 2]^3`` of its local frame.

    Args:
        spec: ranks and shader shape.
        resolution: voxels per axis of the factors (grows with :meth:`upsample`).
        centre: field centre in world units.
        radius: world units per field unit (the uncontracted region is ``|x_field|_inf <= 1``).
        generator: seeds the factor initialisation.
    """

    def __init__(
        self,
        spec: FieldConfig,
        resolution: int,
        centre: np.ndarray,
        radius: float,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.spec = spec
        self.resolution = int(resolution)
        self.register_buffer("centre", torch.as_tensor(np.asarray(centre, np.float32)))
        self.radius = float(radius)
        self.density_planes, self.density_lines = _init_factors(spec.density_rank, resolution, 0.1, generator)
        self.app_planes, self.app_lines = _init_factors(spec.app_rank, resolution, 0.1, generator)
        self.basis = nn.Linear(3 * spec.app_rank, spec.app_dim, bias=False)
        self.shader = Shader(spec)
        # [m, m, m] bool over the contracted cube (z, y, x); a buffer, so it moves with the field between devices,
        # but not in the state dict (write() stores it on its own, compressed).
        self.occupancy: torch.Tensor | None
        self.register_buffer("occupancy", None, persistent=False)

    # -------------------------------------------------------------------------------------------- queries
    def to_field(self, x_world: torch.Tensor) -> torch.Tensor:
        """World points to the field's frame (uncontracted)."""
        return (x_world - self.centre) / self.radius

    def grid_coords(self, x_field: torch.Tensor) -> torch.Tensor:
        """Field-frame points to factor coordinates in [-1, 1] (contracted, halved)."""
        return contract(x_field) / 2

    def occupied(self, coords: torch.Tensor) -> torch.Tensor:
        """Whether each point (factor coordinates) lies in an occupied cell; all True before a mask exists."""
        if self.occupancy is None:
            return torch.ones(coords.shape[0], dtype=torch.bool, device=coords.device)
        m = self.occupancy.shape[0]
        idx = ((coords + 1) / 2 * m).long().clamp(0, m - 1)
        return self.occupancy[idx[:, 2], idx[:, 1], idx[:, 0]]

    def ray_samples(self, o_f: torch.Tensor, d_f: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Factor coordinates ``[B*S, 3]`` and density ``[B, S]`` (zero in cells the occupancy mask rules out) of
        the samples at depths ``t [B, S]`` along field-frame rays ``o_f + t d_f``.

        Without gradients, on the CPU, the fused kernel runs the whole chain in one pass (the renderer's and the
        density-only pass's hot path); otherwise it is the torch path below, the reference.
        """
        if not torch.is_grad_enabled() and vm_kernel.fused_applies(self.density_planes, o_f, d_f, t):
            sigma, coords = vm_kernel.fused_ray_density(
                self.density_planes,
                self.density_lines,
                self.occupancy,
                o_f,
                d_f,
                t,
                self.spec.density_shift,
                self.spec.density_scale,
            )
            return coords, sigma
        coords = self.grid_coords(o_f[:, None, :] + t[..., None] * d_f[:, None, :]).reshape(-1, 3)
        occupied = self.occupied(coords)
        sigma = torch.zeros(coords.shape[0], device=coords.device)
        if occupied.any():
            sigma = sigma.masked_scatter(occupied, self.density(coords[occupied]))
        return coords, sigma.reshape(t.shape)

    def density(self, coords: torch.Tensor) -> torch.Tensor:
        """Volume density (per field unit) at factor coordinates ``[N, 3]``."""
        if vm_kernel.fused_applies(self.density_planes, coords):
            feat = vm_kernel.fused_vm_features(self.density_planes, self.density_lines, coords).sum(1)
        else:
            feat = vm_features(self.density_planes, self.density_lines, coords).sum((0, 1))
        return F.softplus(feat + self.spec.density_shift) * self.spec.density_scale

    def radiance(self, coords: torch.Tensor, viewdirs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        """RGB in [0, 1] at factor coordinates ``[N, 3]`` seen along unit ``viewdirs [N, 3]``.

        Without gradients, on the CPU, the appearance lookup, the basis and the shader's encoding are one pass of
        the fused kernel (:func:`.vm_kernel.fused_shader_input`); the path below is its reference.
        """
        if not torch.is_grad_enabled() and vm_kernel.fused_applies(self.app_planes, coords, viewdirs):
            in_bf16 = Shader.runs_in_bf16(coords, bf16)
            x = vm_kernel.fused_shader_input(
                self.app_planes,
                self.app_lines,
                coords,
                self.basis.weight,
                viewdirs,
                self.spec.feature_pe,
                self.spec.view_pe,
                in_bf16,
                Shader.padded_rows(len(coords), in_bf16),
            )
            return self.shader.shade_encoded(x, len(coords), in_bf16)
        if vm_kernel.fused_applies(self.app_planes, coords):
            feat = vm_kernel.fused_vm_features(self.app_planes, self.app_lines, coords)
        else:
            feat = vm_features(self.app_planes, self.app_lines, coords)
            feat = feat.reshape(-1, feat.shape[-1]).t()
        return self.shader(self.basis(feat), viewdirs, bf16)

    # ------------------------------------------------------------------------------------------ schedule
    @torch.no_grad()
    def upsample(self, resolution: int) -> None:
        """Resample every factor to ``resolution`` voxels per axis (bilinear / linear, corners aligned)."""
        resolution = int(resolution)
        for name in ("density_planes", "app_planes"):
            old = getattr(self, name)
            new = F.interpolate(old.data, size=(resolution, resolution), mode="bilinear", align_corners=True)
            setattr(self, name, nn.Parameter(new.contiguous(memory_format=torch.channels_last)))
        for name in ("density_lines", "app_lines"):
            old = getattr(self, name)
            new = F.interpolate(old.data, size=(resolution, 1), mode="bilinear", align_corners=True)
            setattr(self, name, nn.Parameter(new))
        self.resolution = resolution

    @torch.no_grad()
    def update_occupancy(
        self, cells: int = 128, threshold: float = 1e-4, min_share: float = 2e-3, chunk: int = 1 << 16
    ) -> float:
        """Mark cells whose density could matter; later queries skip the rest. Returns the occupied share.

        A cell is kept when ``1 - exp(-sigma * size)`` at its centre exceeds ``threshold``, with ``size`` the
        cell's side in field units (contraction stretches outer cells by ``1 / (2 - |x|)^2``), dilated by one
        cell so that surfaces between centres survive. A mask keeping less than ``min_share`` of the cube
        means the density has not formed yet; it is not applied (pruning then would empty the field for good).
        The cube is visited a slab of z at a time (about ``chunk`` cells), so that the density's temporaries stay
        small: done whole, they set a long fit's peak memory (benchmarks/results/scale.md).
        """
        device = self.centre.device
        ax = (torch.arange(cells, device=device, dtype=torch.float32) + 0.5) / cells * 2 - 1
        yy, xx = torch.meshgrid(ax, ax, indexing="ij")
        keep = torch.empty(cells, cells, cells, dtype=torch.bool, device=device)
        slab = max(1, chunk // (cells * cells))
        for z0 in range(0, cells, slab):
            zs = ax[z0 : z0 + slab]
            shape = (len(zs), cells, cells)
            coords = torch.stack([xx.expand(shape), yy.expand(shape), zs[:, None, None].expand(shape)], -1)
            coords = coords.reshape(-1, 3)
            sigma = self.density(coords)
            radius = (2 * coords).abs().amax(-1)
            stretch = torch.where(radius > 1, 1 / (2 - radius).clamp_min(1e-2).square(), torch.ones_like(radius))
            alpha = 1 - torch.exp(-sigma * (4.0 / cells) * stretch)
            keep[z0 : z0 + slab] = (alpha > threshold).reshape(shape)
        occupancy = dilate(keep)
        share = float(occupancy.float().mean())
        if share >= min_share:
            self.occupancy = occupancy
        return share

    def factor_parameters(self) -> list[nn.Parameter]:
        return [self.density_planes, self.density_lines, self.app_planes, self.app_lines]

    def network_parameters(self) -> list[nn.Parameter]:
        return [*self.basis.parameters(), *self.shader.parameters()]

    def tv_loss(self) -> torch.Tensor:
        """Total variation of the density planes and lines (mean squared neighbour difference)."""
        p, line = self.density_planes, self.density_lines
        tv = (p[..., 1:, :] - p[..., :-1, :]).square().mean() + (p[..., :, 1:] - p[..., :, :-1]).square().mean()
        return tv + (line[:, :, 1:] - line[:, :, :-1]).square().mean()

    def l1_loss(self) -> torch.Tensor:
        """Mean absolute value of the density factors (sparsity)."""
        return self.density_planes.abs().mean() + self.density_lines.abs().mean()

    def density_regularisers(self) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`tv_loss` and :meth:`l1_loss` (the reference); where the fused kernel applies, one pass of it each
        way."""
        if vm_kernel.fused_applies(self.density_planes, self.density_lines):
            return vm_kernel.fused_density_regularisers(self.density_planes, self.density_lines)
        return self.tv_loss(), self.l1_loss()

    # ---------------------------------------------------------------------------------------------- I/O
    def write(self, group: h5py.Group) -> None:
        """Store the field in ``group``: factors, basis, shader weights, occupancy; shape and frame as attrs."""
        group.attrs["spec"] = _json(asdict(self.spec))
        group.attrs["resolution"] = self.resolution
        group.attrs["centre"] = self.centre.cpu().numpy().astype(np.float64)
        group.attrs["radius"] = self.radius
        group.attrs["units"] = "centre in world units; radius = world units per field unit"
        for name, tensor in self.state_dict().items():
            if name == "centre":
                continue
            group.create_dataset(f"params/{name}", data=tensor.detach().float().cpu().contiguous().numpy())
        if self.occupancy is not None:
            group.create_dataset("occupancy", data=self.occupancy.cpu().numpy(), compression="gzip")

    @classmethod
    def read(cls, group: h5py.Group, device: str = "cpu") -> VMField:
        """Rebuild a field written by :meth:`write`."""
        import json

        spec = FieldConfig(**json.loads(group.attrs["spec"]))
        field = cls(
            spec, int(group.attrs["resolution"]), np.asarray(group.attrs["centre"]), float(group.attrs["radius"])
        )
        state = {name: torch.from_numpy(group["params"][name][()]) for name in _walk(group["params"])}
        state["centre"] = field.centre
        field.load_state_dict(state)  # copies into the channels-last parameters, keeping their layout
        if "occupancy" in group:
            field.occupancy = torch.from_numpy(group["occupancy"][()])
        return field.to(device)


def dilate(mask: torch.Tensor) -> torch.Tensor:
    """A boolean volume dilated by one cell along each axis and diagonal (a 3x3x3 box, as a max pool of size 3
    and padding 1): one shifted OR per side and axis, where ``max_pool3d`` took 70-110 ms at 128^3 on the CPU."""
    out = mask
    for dim in range(mask.dim()):
        grown = out.clone()
        n = out.shape[dim]
        grown.narrow(dim, 1, n - 1).logical_or_(out.narrow(dim, 0, n - 1))
        grown.narrow(dim, 0, n - 1).logical_or_(out.narrow(dim, 1, n - 1))
        out = grown
    return out


def _walk(group: h5py.Group) -> list[str]:
    names: list[str] = []
    group.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return names


def _json(value: dict) -> str:
    import json

    return json.dumps(value, sort_keys=True)


def resolution_schedule(start_voxels: int, final_res: int, steps: int) -> list[int]:
    """Voxels per axis after each of ``steps`` upsamplings, log-spaced in voxel count from ``start_voxels``."""
    if steps <= 0:
        return []
    counts = np.exp(np.linspace(math.log(start_voxels), math.log(final_res**3), steps + 1))[1:]
    return [int(round(c ** (1 / 3))) for c in counts]
