"""The field's fused CPU kernels: the VM factor lookup at points (reference: ``grid_sample``), the density along rays
and their compositing without gradients (references: the torch paths of ``VMField.ray_samples`` and
``volume.composite``), the shader's input encoding (reference: ``field._EncodedInputs``), which, without
gradients, also takes in the appearance lookup and the basis matrix, and the density factors' regularisers
(references: ``VMField.tv_loss`` and ``VMField.l1_loss``).

The fused kernels (``vm_kernel.cpp``) are one torch C++ extension compiled on first use (``make install`` builds
it ahead) for this CPU (``-march=native``) into torch's extension cache, keyed by its source, where it lies and the
CPU.
``--kernel`` chooses: ``torch`` is the reference path, ``fused`` requires the kernels, ``auto`` uses them for
float32 CPU tensors when it builds and falls back to the reference otherwise (with one warning). CUDA tensors
always take the reference path.
"""

from __future__ import annotations

import hashlib
import logging
import platform
from pathlib import Path
from types import ModuleType

import torch

from ..errors import DpsrInputError

log = logging.getLogger("dpsr")

KERNELS = ("auto", "torch", "fused")
_SOURCE = Path(__file__).with_name("vm_kernel.cpp")

_choice = "auto"
_module: ModuleType | None = None
_build_error: str | None = None


def use(kernel: str) -> None:
    """Choose the lookup for this process: ``auto``, ``torch`` (reference) or ``fused`` (built now, or an error)."""
    global _choice
    if kernel not in KERNELS:
        raise DpsrInputError(f"--kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    _choice = kernel
    if kernel == "fused" and load() is None:
        raise DpsrInputError(f"--kernel fused: the fused VM kernel did not build ({_build_error}); use --kernel torch")


def load() -> ModuleType | None:
    """The compiled kernel, building it on first call; ``None`` when it cannot be built (the reason is kept)."""
    global _module, _build_error
    if _module is not None or _build_error is not None:
        return _module
    try:
        from torch.utils import cpp_extension

        # The source's path is in the key too: torch's build files name it, so two checkouts sharing one build
        # would rebuild it (about 40 s) each time the other had been used.
        key = _SOURCE.read_bytes() + str(_SOURCE.resolve()).encode() + _cpu_signature()
        digest = hashlib.sha1(key).hexdigest()[:12]
        log.info("loading the fused VM kernel (compiled once per source version, about a minute)")
        _module = cpp_extension.load(
            name=f"dpsr_vm_kernel_{digest}",
            sources=[str(_SOURCE)],
            extra_cflags=["-O3", "-fopenmp", "-march=native"],
            extra_ldflags=["-fopenmp"],
            verbose=False,
        )
    except Exception as exc:  # a missing compiler or headers: the reference path still works
        _build_error = " ".join(str(exc).split())[:300] or type(exc).__name__
        log.warning("the fused VM kernel is unavailable (%s); using the torch path", _build_error)
    return _module


def _cpu_signature() -> bytes:
    """What ``-march=native`` compiles for: a build cache shared between different CPUs keeps one build per kind."""
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor().encode()
    return "".join(sorted({line for line in cpuinfo if line.startswith(("flags", "model name"))})).encode()


def fused_applies(*tensors: torch.Tensor) -> bool:
    """Whether the chosen kernel is the fused one for these tensors (float32, on the CPU)."""
    if _choice == "torch" or not all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors):
        return False
    return load() is not None


def _require() -> None:
    """Raise, with the build's error, where the fused kernel is unavailable (the ``fused_*`` entry points need it)."""
    if load() is None:
        raise RuntimeError(f"the fused VM kernel is unavailable: {_build_error}")


def _kernel_layout(planes: torch.Tensor, lines: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The field's factors ``[3, R, n, n]`` and ``[3, R, n, 1]`` as the kernels read them, ``[3, n, n, R]`` and
    ``[3, n, R]`` (detached). Channels-last planes are already ``[3, n, n, R]`` in memory: their permute is free."""
    return planes.detach().permute(0, 2, 3, 1).contiguous(), lines.detach()[..., 0].transpose(1, 2).contiguous()


class _FusedVMFeatures(torch.autograd.Function):
    @staticmethod
    def forward(ctx, planes: torch.Tensor, lines: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        planes_hwr, lines_lr = _kernel_layout(planes, lines)
        coords = coords.detach().contiguous()
        ctx.save_for_backward(planes_hwr, lines_lr, coords)
        return _module.forward(planes_hwr, lines_lr, coords)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        planes_hwr, lines_lr, coords = ctx.saved_tensors
        grad_planes, grad_lines, grad_coords = _module.backward(
            grad_out.contiguous(), planes_hwr, lines_lr, coords, bool(ctx.needs_input_grad[2])
        )
        return (
            grad_planes.permute(0, 3, 1, 2) if ctx.needs_input_grad[0] else None,
            grad_lines.transpose(1, 2)[..., None] if ctx.needs_input_grad[1] else None,
            grad_coords if ctx.needs_input_grad[2] else None,
        )


def fused_vm_features(planes: torch.Tensor, lines: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """VM products ``[N, 3R]`` (column ``m * R + r``) at ``coords [N, 3]`` by the fused kernel (which must load)."""
    _require()
    return _FusedVMFeatures.apply(planes, lines, coords)


@torch.no_grad()
def fused_ray_density(
    field_planes: torch.Tensor,
    field_lines: torch.Tensor,
    occupancy: torch.Tensor | None,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    depths: torch.Tensor,
    shift: float,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Density ``[B, S]`` and factor coordinates ``[B*S, 3]`` of the samples at ``depths [B, S]`` along field-frame
    rays ``origins + t dirs`` (no gradients): ``VMField.density`` at ``VMField.grid_coords`` of the points, 0 in
    cells ``occupancy`` (``[M, M, M]`` bool, or None) rules out, by the fused kernel (which must load)."""
    _require()
    planes_hwr, lines_lr = _kernel_layout(field_planes, field_lines)
    mask = torch.empty(0, dtype=torch.bool) if occupancy is None else occupancy.contiguous()
    before_softplus, coords = _module.ray_density(
        planes_hwr, lines_lr, mask, origins.contiguous(), dirs.contiguous(), depths.contiguous(), shift
    )
    return torch.nn.functional.softplus(before_softplus).mul_(scale), coords


@torch.no_grad()
def fused_composite(
    sigma: torch.Tensor, rgb: torch.Tensor | None, depths: torch.Tensor, step_scale: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``volume.composite`` of ``[B, S]`` samples without gradients, one pass per ray by the fused kernel (which must
    load): weights ``[B, S]``, rgb ``[B, 3]`` (black without ``rgb``), depth ``[B]`` and opacity ``[B]``."""
    _require()
    colour = torch.empty(0) if rgb is None else rgb.contiguous()
    weights, out_rgb, depth, acc = _module.composite(
        sigma.contiguous(), depths.contiguous(), step_scale.contiguous(), colour
    )
    return weights, out_rgb, depth, acc


@torch.no_grad()
def fused_shader_input(
    planes: torch.Tensor,
    lines: torch.Tensor,
    coords: torch.Tensor,
    basis_weight: torch.Tensor,
    viewdirs: torch.Tensor,
    a_pe: int,
    b_pe: int,
    bfloat16: bool,
    rows: int,
) -> torch.Tensor:
    """The shader's input at ``coords [N, 3]`` without gradients, by the fused kernel (which must load): the VM
    features of ``planes``/``lines``, times ``basis_weight [D, 3R]``, encoded with ``viewdirs [N, 3]`` as
    :func:`fused_encoding` does (``rows`` >= N, zero-padded)."""
    _require()
    planes_hwr, lines_lr = _kernel_layout(planes, lines)
    return _module.shader_input(
        planes_hwr,
        lines_lr,
        coords.contiguous(),
        basis_weight.detach().t().contiguous(),
        viewdirs.contiguous(),
        a_pe,
        b_pe,
        bfloat16,
        rows,
    )


class _FusedEncoding(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor, a_pe: int, b_pe: int, bfloat16: bool, rows: int):
        a, b = a.detach().contiguous(), b.detach().contiguous()
        ctx.save_for_backward(a, b)
        ctx.frequencies = (a_pe, b_pe)
        return _module.encode(a, b, a_pe, b_pe, bfloat16, rows)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        a, b = ctx.saved_tensors
        grad_a, grad_b = _module.encode_backward(grad.contiguous(), a, b, *ctx.frequencies)
        return grad_a, grad_b, None, None, None, None


def fused_encoding(
    a: torch.Tensor, b: torch.Tensor, a_pe: int, b_pe: int, bfloat16: bool, rows: int | None = None
) -> torch.Tensor:
    """``[a, sin(2^k a), cos(2^k a), b, sin(2^k b), cos(2^k b)]`` per point (``field._EncodedInputs``'s layout)
    by the fused kernel (which must load), in bfloat16 or float32; ``rows`` (at least the points) pads with zeros."""
    _require()
    return _FusedEncoding.apply(a, b, a_pe, b_pe, bfloat16, a.shape[0] if rows is None else rows)


class _FusedDensityRegularisers(torch.autograd.Function):
    @staticmethod
    def forward(ctx, planes: torch.Tensor, lines: torch.Tensor):
        planes_hwr, lines_lr = _kernel_layout(planes, lines)
        ctx.save_for_backward(planes_hwr, lines_lr)
        tv, l1 = _module.regularisers(planes_hwr, lines_lr).unbind()
        return tv, l1

    @staticmethod
    def backward(ctx, grad_tv: torch.Tensor, grad_l1: torch.Tensor):
        planes_hwr, lines_lr = ctx.saved_tensors
        grad_planes, grad_lines = _module.regularisers_backward(planes_hwr, lines_lr, float(grad_tv), float(grad_l1))
        return grad_planes.permute(0, 3, 1, 2), grad_lines.transpose(1, 2)[..., None]


def fused_density_regularisers(planes: torch.Tensor, lines: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``VMField.tv_loss`` and ``VMField.l1_loss`` of factors ``[3, R, n, n]`` and ``[3, R, n, 1]``, each with its
    gradient in one pass, by the fused kernel (which must load)."""
    _require()
    return _FusedDensityRegularisers.apply(planes, lines)
