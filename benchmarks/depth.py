"""Depth priors against synthetic ground truth, and ViT forward time on CPU.

Table 1: a 100-frame synthetic corridor walk (20 m, 0.2 m per frame) at 160x120: Abs Rel, Sq Rel, RMSE and
the share of pixels scored, after per-frame median scaling, plus frames/s, for the geometric prior (with and
without the multi-view pose refinement, ``--pose-rounds``), a constant
depth (the trivial baseline) and the ground truth itself (a check of the evaluation: errors must be 0).
Table 2: forward time per frame at 384 px (shorter side; 384x512 input) for DPT-Hybrid and DA-V2-S with
random weights (timing only: no checkpoint can be downloaded here).
Run: `make bench` or `.venv/bin/python benchmarks/depth.py`.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from stages.common import progress
from stages.common.artifacts import open_artifact
from stages.common.datasets import load_ground_truth
from stages.common.frames import FrameOptions
from stages.depth.geometric import GeometricConfig
from stages.depth.run import DepthConfig, run
from stages.depth.vit import SPECS, build_model, preprocess
from stages.evaluate.depth import evaluate_depth, inverse_to_depth
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth


def score(name: str, names, preds, gts, fps: str) -> str:
    e = evaluate_depth(name, names, preds, gts, "median")
    return (
        f"| {name} | {e.mean('abs_rel'):.3f} | {e.mean('sq_rel'):.3f} | {e.mean('rmse'):.3f} | "
        f"{100 * np.mean(e.valid_fraction):.1f} % | {fps} |"
    )


def main() -> None:
    progress.set_enabled(False)
    torch.set_num_threads(os.cpu_count() or 1)
    print(f"cores: {os.cpu_count()}\n")
    print("| prior (median scaling) | Abs Rel | Sq Rel (m) | RMSE (m) | pixels scored | frames/s |")
    print("|---|---|---|---|---|---|")
    lows: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = synth(SynthConfig(frames=100, width=160, height=120, distance=20.0), Path(tmp) / "corridor")
        gt = load_ground_truth(scene)
        for label, rounds in (("geometric", 0), ("geometric --pose-rounds 10", 10)):
            start = time.perf_counter()
            artifact = run(
                DepthConfig(frames=FrameOptions(), geometric=GeometricConfig(pose_rounds=rounds)),
                scene,
                Path(tmp) / f"depth{rounds}.h5",
            )
            wall = time.perf_counter() - start
            with open_artifact(artifact, "depth") as (f, header):
                inv = f["depth/inv_depth"][()].astype(np.float32)
                conf = f["depth/confidence"][()].astype(np.float32)
                low = int(f["depth/low_parallax"][()].sum())
            names = header.frame_names
            gts = [gt.depth_m(k) for k in range(len(names))]
            preds = [inverse_to_depth(x, (120, 160)) for x in inv]
            print(score(f"{label} (all pixels)", names, preds, gts, f"{len(names) / wall:.1f}"))
            measured = [np.where(c > 0.1, p, 0.0) for p, c in zip(preds, conf)]
            print(score(f"{label} (confidence > 0.1)", names, measured, gts, "-"))
            lows.append(f"{label}: {low} of {len(names)}")
        print(score("constant depth", names, [np.ones_like(g) for g in gts], gts, "-"))
        print(score("ground truth", names, gts, gts, "-"))
        print(f"\nframes flagged low-parallax: {'; '.join(lows)}")
    print("\n| network | input | forward s/frame fp32 | forward s/frame bf16 |")
    print("|---|---|---|---|")
    for name in ("dpt-hybrid", "da2-vits"):
        spec = SPECS[name]
        model = build_model(spec).eval()
        x = preprocess(torch.rand(1, 3, 240, 320), spec, 384)
        times = []
        for bf16 in (False, True):
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                model(x)
                start = time.perf_counter()
                for _ in range(3):
                    model(x)
                times.append((time.perf_counter() - start) / 3)
        print(f"| {name} | {x.shape[-2]}x{x.shape[-1]} | {times[0]:.2f} | {times[1]:.2f} |")


if __name__ == "__main__":
    main()
