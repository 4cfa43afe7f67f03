"""One local field on known poses: held-out view quality, with and without depth guidance.

A 40-frame synthetic corridor (128x96, 6 m walk), ground-truth poses, the weight-free geometric depth prior.
Rows: the default fit (depth-guided sampling + normalised depth loss); without depth-guided sampling (its 16
surface samples become stratified ones, so every row shades 64 samples per ray); without the depth loss.
Columns: held-out PSNR / SSIM / LPIPS (every 10th frame, via `dpsr render` + `dpsr evaluate --render`),
training rays/s and wall time of the fit. The default variant runs once per `--kernels` entry (the VM lookup:
`torch`, the `grid_sample` reference, against `fused`, the compiled kernel), side by side in one run; the other
variants use the last kernel. A second table times the factor layouts: stacked `[3, R, n, n]`
planes (one `grid_sample` for all three) against one call per plane (TensoRF's) and the fused kernel, forward +
backward.
Run: `make bench` or `.venv/bin/python benchmarks/fit.py [--iters N] [--kernels torch,fused]`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import h5py
import torch

from stages.common import progress
from stages.common.frames import FrameOptions
from stages.common.radiance import vm_kernel
from stages.common.radiance.field import FieldConfig, VMField, vm_features, vm_features_separate
from stages.common.radiance.volume import SamplingConfig
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth_run
from stages.evaluate.run import EvaluateConfig
from stages.evaluate.run import run as evaluate
from stages.fit.run import FitConfig
from stages.fit.run import run as fit
from stages.fit.trainer import FieldTrainingConfig
from stages.render.run import RenderConfig
from stages.render.run import run as render
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth


def layout_timing(resolution: int = 128, points: int = 1024 * 64, repeats: int = 5) -> list[tuple[str, float]]:
    field = VMField(FieldConfig(), resolution, torch.zeros(3).numpy(), 1.0)
    coords = torch.rand(points, 3) * 2 - 1
    rows = []
    for name, fn in (
        ("stacked [3,R,n,n], channels_last", vm_features),
        ("one grid_sample per plane (TensoRF)", vm_features_separate),
        ("fused kernel, [N, 3R] out", vm_kernel.fused_vm_features),
    ):
        for _ in range(2):
            fn(field.app_planes, field.app_lines, coords).sum().backward()
        start = time.perf_counter()
        for _ in range(repeats):
            fn(field.app_planes, field.app_lines, coords).sum().backward()
        rows.append((name, (time.perf_counter() - start) / repeats))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iters", type=int, default=FieldTrainingConfig.iters)
    parser.add_argument("--kernels", default="torch,fused", help="VM lookups to time the default variant with")
    args = parser.parse_args()
    kernels = args.kernels.split(",")
    progress.set_enabled(False)
    torch.set_num_threads(os.cpu_count() or 1)
    print(
        f"cores: {os.cpu_count()}, date: {time.strftime('%Y-%m-%d')}, iters: {args.iters}, rays/step: "
        f"{FieldTrainingConfig.rays}\n"
    )
    variants = [("depth-guided + depth loss (default)", kernel, FitConfig()) for kernel in kernels] + [
        ("no depth-guided sampling", kernels[-1], FitConfig(sampling=SamplingConfig(strat=64, surface=0))),
        ("no depth loss", kernels[-1], FitConfig(train=FieldTrainingConfig(depth_weight=0.0))),
    ]
    print("| variant | kernel | PSNR | SSIM | LPIPS | train rays/s | fit wall s |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = synth(SynthConfig(frames=40, width=128, height=96, distance=6.0, seed=1), tmp / "scene")
        depth = depth_run(DepthConfig(frames=FrameOptions()), scene, tmp / "depth.h5")
        for k, (name, kernel, config) in enumerate(variants):
            config.train.iters = args.iters
            config.device = "cpu"
            config.kernel = kernel
            start = time.perf_counter()
            out = fit(config, scene, tmp / f"fit{k}.h5", poses="gt", depth=depth)
            wall = time.perf_counter() - start
            with h5py.File(out) as f:
                rays_per_s = float(f["fit"].attrs["rays_per_s"])
            rendered = render(RenderConfig(device="cpu", kernel=kernel), out, tmp / f"render{k}")
            report = evaluate(EvaluateConfig(), scene, tmp / f"report{k}", render=rendered)
            r = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
            lpips = "n/a" if r["lpips"] is None else f"{r['lpips']:.3f}"
            print(
                f"| {name} | {kernel} | {r['psnr']:.2f} | {r['ssim']:.3f} | {lpips} | {rays_per_s:.0f} | {wall:.0f} |",
                flush=True,
            )
    print("\n| factor layout (res 128, 65k points, appearance rank 24) | forward + backward s |")
    print("|---|---|")
    for name, seconds in layout_timing():
        print(f"| {name} | {seconds:.3f} |")


if __name__ == "__main__":
    main()
