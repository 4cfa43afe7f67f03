"""``--device cuda`` for depth, fit and render, checked against the CPU path. Skipped where torch sees no GPU."""

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import open_artifact
from stages.common.radiance.field import FieldConfig, VMField, vm_features, vm_features_separate
from stages.common.radiance.rays import camera_rays, pixel_grid
from stages.common.radiance.volume import SamplingConfig, render_image, render_rays
from stages.depth.vit import SPECS, build_model
from tests.conftest import FIXED_POSE_FIT

pytestmark = pytest.mark.cuda
runner = CliRunner()
ON_CUDA = [arg if arg != "cpu" else "cuda" for arg in FIXED_POSE_FIT]


def _invoke(*args):
    result = runner.invoke(app, ["-q", *map(str, args)])
    assert result.exit_code == 0, result.output
    return result


def _field(seed: int = 0) -> VMField:
    field = VMField(FieldConfig(density_shift=0.0), 16, np.zeros(3), 1.0, torch.Generator().manual_seed(seed))
    field.update_occupancy(cells=16)
    return field


def test_vm_lookup_and_its_gradients_agree_with_the_cpu():
    torch.manual_seed(0)
    planes, lines = torch.randn(3, 4, 16, 16), torch.randn(3, 4, 16, 1)
    coords = torch.rand(500, 3) * 2 - 1
    values, grads = [], []
    for device in ("cpu", "cuda"):
        p = planes.to(device).requires_grad_()
        out = vm_features(p, lines.to(device), coords.to(device))
        out.square().sum().backward()
        values.append(out.cpu())
        grads.append(p.grad.cpu())
    assert torch.allclose(values[0], values[1], atol=1e-5)
    assert torch.allclose(grads[0], grads[1], atol=1e-4)
    assert torch.allclose(vm_features_separate(planes.cuda(), lines.cuda(), coords.cuda()).cpu(), values[0], atol=1e-5)


def test_rendering_a_field_on_the_gpu_matches_the_cpu():
    field = _field()
    K = torch.tensor([20.0, 20.0, 16.0, 12.0])
    c2w = torch.eye(4)
    spec = SamplingConfig(strat=16, surface=4, bf16=False)
    cpu = render_image(field, K, c2w, 32, 24, spec)
    gpu = render_image(field.cuda(), K.cuda(), c2w.cuda(), 32, 24, spec)
    for name in ("rgb", "acc"):
        assert torch.allclose(cpu[name], gpu[name].cpu(), atol=1e-4), name
    # Training-mode rays (jittered, with gradients) run on the device and back-propagate into its factors.
    origins, dirs = camera_rays(K.cuda(), c2w.cuda().expand(64, 4, 4), pixel_grid(32, 24, device="cuda")[:64])
    out = render_rays(field, origins, dirs, spec, training=True)
    out["rgb"].sum().backward()
    assert field.app_planes.grad is not None and field.app_planes.grad.is_cuda


def test_depth_fit_and_render_run_on_cuda_and_agree_with_cpu(fit_scene, fixed_pose_fit, tmp_path):
    folder, depth, _ = fit_scene
    # A ViT prior on the GPU: an official layout with random weights, against the same weights on the CPU.
    torch.manual_seed(0)
    weights = tmp_path / "vits.pt"
    torch.save(build_model(SPECS["da2-vits"]).state_dict(), weights)
    priors = {}
    for device in ("cpu", "cuda"):
        out = tmp_path / f"depth_{device}.h5"
        _invoke("depth", folder, "--model", "da2-vits", "--weights", weights, "--device", device, "-o", out)
        with open_artifact(out, "depth") as (f, _):
            priors[device] = f["depth/inv_depth"][()].astype(np.float32)
    assert np.abs(priors["cpu"] - priors["cuda"]).max() < 1e-2  # float16 storage of median-1 inverse depth
    # A fit on the GPU reaches about the CPU fit's held-out PSNR; its renders on either device agree.
    fit = tmp_path / "fit_cuda.h5"
    _invoke("fit", folder, "--poses", "gt", "--depth", depth, "-o", fit, *ON_CUDA)
    with h5py.File(fit) as f, h5py.File(fixed_pose_fit) as g:
        assert f["fit/test_psnr"][()].mean() > g["fit/test_psnr"][()].mean() - 1.5
    views = {}
    for device in ("cpu", "cuda"):
        out = tmp_path / f"render_{device}"
        _invoke("render", fit, "--device", device, "-o", out)
        with open_artifact(out / "render.h5", "render") as (f, _):
            views[device] = f["render/rgb"][()].astype(np.float64)
    assert np.abs(views["cpu"] - views["cuda"]).mean() < 1.0  # on the 0-255 scale


def test_incremental_fit_with_pose_refinement_runs_on_cuda(fit_scene, tmp_path):
    folder, depth, _ = fit_scene
    track = tmp_path / "track.h5"
    _invoke("track", folder, "--depth", depth, "--features", "image", "--no-global-ba", "-o", track)
    fit = tmp_path / "fit.h5"
    tiny = ["--init-iters", "4", "--iters-per-frame", "2", "--refine-iters", "2", "--rays", "128", "--final-res", "16"]
    _invoke("fit", folder, "--track", track, "--depth", depth, *tiny, "--device", "cuda", "-o", fit)
    with h5py.File(fit) as f:
        assert np.isfinite(f["poses/c2w"][()]).all() and len(f["fields"]) >= 1
