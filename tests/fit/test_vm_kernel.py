"""The fused CPU kernels against their references: the VM lookup (two ``grid_sample`` calls and a product), the
density and compositing along rays, and the shader's input (``field._EncodedInputs``, and the appearance lookup and
basis before it), and the density factors' regularisers (``VMField.tv_loss``, ``VMField.l1_loss``)."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
import torch

from stages.common.errors import DpsrInputError
from stages.common.radiance import vm_kernel
from stages.common.radiance.field import MLP_ROWS, FieldConfig, Shader, VMField, _EncodedInputs, vm_features
from stages.common.radiance.volume import composite

pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="no C++ compiler to build the fused kernel")


@pytest.fixture(autouse=True)
def _auto_kernel():
    yield
    vm_kernel.use("auto")


def _factors(rank: int, n: int, seed: int, channels_last: bool = True):
    g = torch.Generator().manual_seed(seed)
    planes = 0.3 * torch.randn(3, rank, n, n, generator=g)
    if channels_last:
        planes = planes.contiguous(memory_format=torch.channels_last)
    lines = 0.3 * torch.randn(3, rank, n, 1, generator=g)
    return planes.requires_grad_(), lines.requires_grad_()


def _points(count: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    inside = torch.rand(count, 3, generator=g) * 2 - 1
    # Beyond the cube (zero padding), on its faces and on cell edges, where a corner's weight is exactly 0 or 1.
    beyond = torch.rand(count // 4, 3, generator=g) * 3 - 1.5
    faces = torch.tensor([[-1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [0.0, 0.5, -0.5]])
    return torch.cat([inside, beyond, faces]).requires_grad_()


def _reference(planes, lines, coords):
    out = vm_features(planes, lines, coords)
    return out.reshape(-1, out.shape[-1]).t()


@pytest.mark.parametrize(("rank", "n", "channels_last"), [(8, 17, True), (24, 40, True), (5, 9, False)])
def test_fused_values_and_gradients_match_the_reference(rank, n, channels_last):
    planes, lines = _factors(rank, n, seed=rank, channels_last=channels_last)
    coords = _points(3000, seed=n)
    upstream = torch.randn(len(coords), 3 * rank, generator=torch.Generator().manual_seed(7))
    expected = _reference(planes, lines, coords)
    grads_expected = torch.autograd.grad(expected, (planes, lines, coords), upstream)
    fused = vm_kernel.fused_vm_features(planes, lines, coords)
    grads_fused = torch.autograd.grad(fused, (planes, lines, coords), upstream)
    assert fused.shape == expected.shape
    torch.testing.assert_close(fused, expected, atol=1e-5, rtol=1e-5)
    for name, got, want in zip(("planes", "lines", "coords"), grads_fused, grads_expected):
        assert got.shape == want.shape, name
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5, msg=name)


def test_fused_kernel_without_coordinate_gradients_leaves_them_out():
    planes, lines = _factors(4, 11, seed=1)
    coords = _points(200, seed=2).detach()
    out = vm_kernel.fused_vm_features(planes, lines, coords)
    grad_planes, grad_lines = torch.autograd.grad(out.square().sum(), (planes, lines))
    ref_planes, ref_lines = torch.autograd.grad(_reference(planes, lines, coords).square().sum(), (planes, lines))
    torch.testing.assert_close(grad_planes, ref_planes, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad_lines, ref_lines, atol=1e-5, rtol=1e-5)


def test_a_field_gives_the_same_density_radiance_and_pose_gradient_with_either_kernel():
    torch.manual_seed(0)  # the shader's layers and the directions draw from the global stream: fix it
    field = VMField(FieldConfig(density_rank=3, app_rank=4, hidden=16), 13, np.zeros(3), 1.0, torch.Generator())
    with torch.no_grad():
        field.density_planes.add_(1.0)  # densities well above softplus's floor, so gradients are not tiny
    shift = torch.zeros(3, requires_grad=True)  # stands for a pose: the points move with it
    base = _points(500, seed=3).detach() * 0.9
    dirs = torch.nn.functional.normalize(torch.randn(len(base), 3), dim=-1)
    results = {}
    for kernel in ("torch", "fused"):
        vm_kernel.use(kernel)
        coords = base + shift
        sigma, rgb = field.density(coords), field.radiance(coords, dirs)
        loss = sigma.sum() + rgb.square().sum()  # sums: a pose gradient far above the tolerance below
        grads = torch.autograd.grad(loss, [shift, field.density_planes, field.app_lines])
        results[kernel] = (sigma.detach(), rgb.detach(), grads)
    (s0, c0, g0), (s1, c1, g1) = results["torch"], results["fused"]
    torch.testing.assert_close(s1, s0, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(c1, c0, atol=1e-5, rtol=1e-5)
    for got, want in zip(g1, g0):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert g0[0].abs().max() > 1e-2  # the pose gradient is really exercised


@pytest.mark.parametrize("masked", [False, True])
def test_fused_ray_samples_match_the_torch_path(masked):
    """Points along rays, through contraction (far samples), the occupancy mask and the density, in one pass."""
    torch.manual_seed(0)
    field = VMField(FieldConfig(density_rank=4, app_rank=4, hidden=16), 15, np.zeros(3), 1.0, torch.Generator())
    with torch.no_grad():
        field.density_planes.add_(1.0)
        field.density_lines.add_(1.0)
        # Softplus's linear branch (above 20) and its exponential one both occur.
        field.density_planes[0, :, :4] += 10.0
    if masked:
        field.occupancy = torch.rand(16, 16, 16, generator=torch.Generator().manual_seed(1)) > 0.4
    g = torch.Generator().manual_seed(2)
    origins = torch.rand(300, 3, generator=g) * 1.6 - 0.8
    dirs = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=-1)
    depths = torch.sort(torch.rand(300, 24, generator=g) * 30, -1).values  # most leave the cube: contraction
    results = {}
    for kernel in ("torch", "fused"):
        vm_kernel.use(kernel)
        with torch.no_grad():
            results[kernel] = field.ray_samples(origins, dirs, depths)
    (c0, s0), (c1, s1) = results["torch"], results["fused"]
    torch.testing.assert_close(c1, c0, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(s1, s0, atol=1e-5, rtol=1e-5)
    assert (s0 > 20 * field.spec.density_scale).any() and (s0[s0 > 0] < 10 * field.spec.density_scale).any()
    assert masked == bool((s0 == 0).any())
    # With gradients the torch path runs, so poses and factors still learn through it.
    vm_kernel.use("fused")
    _, sigma = field.ray_samples(origins.requires_grad_(), dirs, depths)
    assert sigma.requires_grad


def _encoding_inputs(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    features = 4 * torch.randn(count, 7, generator=g)
    # Quadrant boundaries, zero, and values beyond the polynomials' range (taken by libm instead).
    features[:8, 0] = torch.tensor([0.0, np.pi / 2, -np.pi / 2, np.pi, -np.pi, 2e4, -3e5, 12345.678])
    dirs = torch.nn.functional.normalize(torch.randn(count, 3, generator=g), dim=-1)
    return features.requires_grad_(), dirs.requires_grad_()


def _assert_same_input_gradients(got, want, inputs, upstream):
    """``got`` and ``want`` (outputs of ``inputs``) pass ``upstream`` back to the same gradients, within 1e-5."""
    for g, w in zip(torch.autograd.grad(got, inputs, upstream), torch.autograd.grad(want, inputs, upstream)):
        torch.testing.assert_close(g, w, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("feature_pe", "view_pe"), [(2, 2), (0, 3), (4, 0), (1, 2)])
def test_fused_encoding_matches_the_reference_in_value_and_gradient(feature_pe, view_pe):
    features, dirs = _encoding_inputs(1000, seed=feature_pe + 10 * view_pe)
    expected = _EncodedInputs.apply(features, dirs, feature_pe, view_pe, None)
    fused = vm_kernel.fused_encoding(features, dirs, feature_pe, view_pe, False)
    assert fused.shape == expected.shape and fused.dtype == torch.float32
    torch.testing.assert_close(fused, expected, atol=1e-5, rtol=1e-5)
    upstream = torch.randn(expected.shape, generator=torch.Generator().manual_seed(3))
    _assert_same_input_gradients(fused, expected, (features, dirs), upstream)


def test_fused_encoding_in_bfloat16_is_the_rounded_float32_encoding():
    features, dirs = _encoding_inputs(1000, seed=5)
    expected = _EncodedInputs.apply(features, dirs, 2, 2, None)
    fused = vm_kernel.fused_encoding(features, dirs, 2, 2, True)
    assert fused.dtype == torch.bfloat16
    # Rounded to nearest: within half a bfloat16 step (2^-8 relative) of the float32 values.
    assert ((fused.float() - expected).abs() <= expected.abs() * 2.0**-8 + 1e-30).all()
    upstream = torch.randn(expected.shape, generator=torch.Generator().manual_seed(6)).to(torch.bfloat16)
    reference = _EncodedInputs.apply(features, dirs, 2, 2, torch.bfloat16)
    _assert_same_input_gradients(fused, reference, (features, dirs), upstream)


def test_fused_encoding_carries_nan_through():
    features, dirs = _encoding_inputs(20, seed=8)
    features = features.detach().clone()
    features[3, 2] = float("nan")
    for bfloat16 in (False, True):
        out = vm_kernel.fused_encoding(features, dirs.detach(), 2, 2, bfloat16).float()
        assert out[3].isnan().sum() == 5 and not out[[0, 1, 2, 4]].isnan().any()


@pytest.mark.parametrize("kernel", ["torch", "fused"])
def test_the_shader_pads_its_bfloat16_batches_without_changing_them(kernel):
    vm_kernel.use(kernel)
    shader = Shader(FieldConfig(app_dim=7, hidden=16))
    features, dirs = _encoding_inputs(MLP_ROWS + 37, seed=9)
    padded = shader(features, dirs, bf16=True)
    x = _EncodedInputs.apply(features, dirs, shader.spec.feature_pe, shader.spec.view_pe, torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        direct = torch.sigmoid(shader.mlp(x).float())
    assert padded.shape == (MLP_ROWS + 37, 3)
    torch.testing.assert_close(padded, direct, atol=2e-3, rtol=0)
    grad_padded = torch.autograd.grad(padded.sum(), features)[0]
    grad_direct = torch.autograd.grad(direct.sum(), features)[0]
    torch.testing.assert_close(grad_padded, grad_direct, atol=2e-3, rtol=1e-2)


def test_fused_compositing_matches_the_torch_path():
    g = torch.Generator().manual_seed(11)
    sigma = torch.rand(200, 20, generator=g) * 5
    sigma[sigma < 1.5] = 0.0  # empty stretches
    sigma[:10] *= 1e4  # rays that turn opaque at once
    sigma[100:] *= 0.02  # and faint ones that stay mostly clear
    t = torch.sort(torch.rand(200, 20, generator=g) * 8 + 0.1, -1).values
    step_scale = torch.rand(200, generator=g) + 0.5
    rgb = torch.rand(200, 20, 3, generator=g)
    for colour in (rgb, None):
        results = {}
        for kernel in ("torch", "fused"):
            vm_kernel.use(kernel)
            with torch.no_grad():
                results[kernel] = composite(sigma, colour, t, step_scale)
        for name in ("rgb", "depth", "acc", "weights"):
            torch.testing.assert_close(results["fused"][name], results["torch"][name], atol=1e-5, rtol=1e-6)
    assert (results["torch"]["acc"] > 0.99).any() and (results["torch"]["acc"] < 0.5).any()


@pytest.mark.parametrize("bf16", [False, True])
def test_the_shader_input_in_one_pass_matches_the_separate_steps(bf16):
    """Without gradients the appearance lookup, the basis and the encoding are one kernel; with gradients (or with
    the torch kernel) they are separate steps, which it must match: to round-off in float32, and in bfloat16 to
    the separate fused steps' rounding (the torch lookup's own round-off can move a bfloat16 rounding)."""
    torch.manual_seed(0)
    field = VMField(FieldConfig(app_rank=6, app_dim=9, hidden=16), 21, np.zeros(3), 1.0, torch.Generator())
    with torch.no_grad():
        for p in field.parameters():
            p.normal_(0.0, 0.5)
    coords = _points(700, seed=12).detach()  # beyond the cube and on its faces too
    dirs = torch.nn.functional.normalize(torch.randn(len(coords), 3), dim=-1)
    with torch.no_grad():
        one_pass = field.radiance(coords, dirs, bf16)
        vm_kernel.use("torch")
        reference = field.radiance(coords, dirs, bf16)
        vm_kernel.use("auto")
    separate = field.radiance(coords, dirs, bf16).detach()  # gradients on: the separate fused steps
    torch.testing.assert_close(one_pass, separate, atol=1e-6 if not bf16 else 2e-3, rtol=0)
    torch.testing.assert_close(one_pass, reference, atol=1e-5 if not bf16 else 2e-2, rtol=0)
    assert one_pass.std() > 0.05  # the colours really vary


@pytest.mark.parametrize(("rank", "n", "channels_last"), [(8, 17, True), (3, 2, True), (5, 9, False)])
def test_fused_density_regularisers_match_the_field_s_tv_and_l1(rank, n, channels_last):
    field = VMField(FieldConfig(density_rank=rank, app_rank=2, hidden=8), n, np.zeros(3), 1.0, torch.Generator())
    planes, lines = _factors(rank, n, seed=n, channels_last=channels_last)
    with torch.no_grad():
        planes[0, 0, 0, 0] = 0.0  # |x| at 0: gradient 0, as torch's
    field.density_planes, field.density_lines = torch.nn.Parameter(planes), torch.nn.Parameter(lines)
    params = (field.density_planes, field.density_lines)
    tv_weight, l1_weight = 0.05, 3e-3  # distinct, so a swapped gradient would show
    want = (field.tv_loss(), field.l1_loss())
    grads_want = torch.autograd.grad(tv_weight * want[0] + l1_weight * want[1], params)
    got = vm_kernel.fused_density_regularisers(*params)
    grads_got = torch.autograd.grad(tv_weight * got[0] + l1_weight * got[1], params)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
    for a, b in zip(grads_got, grads_want):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, atol=1e-7, rtol=1e-5)
    l1_only = vm_kernel.fused_density_regularisers(*params)[1]
    assert torch.autograd.grad(l1_only, params[0])[0][0, 0, 0, 0] == 0
    assert all(g.abs().max() > 0 for g in grads_want)


def test_torch_kernel_is_the_reference_path(monkeypatch):
    def fail(*args):
        raise AssertionError("the fused kernel ran")

    fused = ("fused_vm_features", "fused_encoding", "fused_shader_input", "fused_ray_density", "fused_composite")
    for name in (*fused, "fused_density_regularisers"):
        monkeypatch.setattr(vm_kernel, name, fail)
    vm_kernel.use("torch")
    field = VMField(FieldConfig(density_rank=2, app_rank=2, hidden=8), 5, np.zeros(3), 1.0)
    coords = torch.rand(10, 3) * 2 - 1
    for gradients in (True, False):
        with torch.set_grad_enabled(gradients):
            field.radiance(coords, torch.nn.functional.normalize(torch.randn(10, 3), dim=-1))
            field.density(coords)
            _, sigma = field.ray_samples(torch.zeros(2, 3), torch.ones(2, 3), torch.rand(2, 4))
            composite(sigma, None, torch.rand(2, 4), torch.ones(2))
    field.density_regularisers()


def test_a_kernel_that_does_not_build_falls_back_or_refuses_in_one_line(monkeypatch, tmp_path, caplog):
    broken = tmp_path / "broken.cpp"
    broken.write_text("this is not C++\n")
    monkeypatch.setattr(vm_kernel, "_SOURCE", broken)
    monkeypatch.setattr(vm_kernel, "_module", None)
    monkeypatch.setattr(vm_kernel, "_build_error", None)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "build"))
    with caplog.at_level(logging.WARNING, logger="dpsr"):
        vm_kernel.use("auto")
        assert not vm_kernel.fused_applies(torch.zeros(1))
    assert "unavailable" in caplog.text
    with pytest.raises(DpsrInputError, match="--kernel fused") as refused:
        vm_kernel.use("fused")
    assert "\n" not in str(refused.value)
    with pytest.raises(DpsrInputError, match="--kernel must be one of"):
        vm_kernel.use("cuda-graph")
