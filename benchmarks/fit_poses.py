"""Does ``dpsr fit`` improve the poses it refines? The track's ATE and RPE_r beside the fit's, per loop variant.

A synthetic corridor (``--frames``, 320x240, 0.2 m a frame, seed ``--seed``), the geometric depth prior and the
default track, then the incremental fit (``--preset`` at ``--size``, default 96x72 as in ``make demo``) once per
``--variants`` entry: ``preset`` or comma-separated ``IncrementalConfig`` overrides such as
``lr_rotation=5e-4,lr_translation=5e-5``.
Ground truth is used only to score. Columns: ATE after Sim(3) alignment (m), RMS of the frame-to-frame rotation
error (deg), mean held-out PSNR, the fit's wall time.
Run: ``.venv/bin/python benchmarks/fit_poses.py [--frames 40] [--variants "preset;fba_weight=10"]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from stages.common import progress
from stages.common.datasets import load_ground_truth
from stages.common.geometry import invert_pose, motion
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth
from stages.evaluate.poses import evaluate_poses
from stages.fit.presets import fit_preset
from stages.fit.run import run as fit
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.run import TrackConfig
from stages.track.run import run as track


def scores(c2w: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """ATE (Sim(3), m) and the RMS frame-to-frame rotation error (degrees)."""
    n = len(c2w)
    ate = evaluate_poses("", [str(k) for k in range(n)], c2w, np.ones(n, bool), np.arange(n), truth, "sim3", 1.0)
    errors = []
    for k in range(1, n):
        true_step, step = invert_pose(truth[k]) @ truth[k - 1], invert_pose(c2w[k]) @ c2w[k - 1]
        errors.append(motion(invert_pose(true_step) @ step)[1])
    return ate.ate_rmse, float(np.sqrt(np.mean(np.square(errors))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--size", default="96x72", help="the fit's working size WxH")
    parser.add_argument(
        "--variants",
        default="preset;lr_rotation=5e-4,lr_translation=5e-5",
        help="';'-separated; each 'preset' or comma-separated IncrementalConfig overrides (name=value)",
    )
    parser.add_argument("--work", type=Path, default=None, help="keep the artifacts here")
    args = parser.parse_args()
    progress.set_enabled(False)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        scene = synth(SynthConfig(frames=args.frames, distance=0.2 * args.frames, seed=args.seed), work / "scene")
        prior = depth(DepthConfig(), scene, work / "depth.h5")
        tracked = track(TrackConfig(), scene, work / "track.h5", depth=prior)
        truth = load_ground_truth(scene).c2w
        with h5py.File(tracked) as f:
            ate, rpe_r = scores(f["poses/c2w"][()], truth)
        print(
            f"cores: {os.cpu_count()}; corridor of {args.frames} frames, seed {args.seed}; "
            f"fit --preset {args.preset} --size {args.size}\n"
        )
        print("| poses | ATE (m) | RPE_r (deg/frame) | held-out PSNR (dB) | fit wall (s) |\n|---|---|---|---|---|")
        print(f"| the track (input) | {ate:.4f} | {rpe_r:.3f} | - | - |", flush=True)
        for variant in args.variants.split(";"):
            overrides = {} if variant == "preset" else dict(item.split("=") for item in variant.split(","))
            config = fit_preset(args.preset)
            config.frames = replace(config.frames, size=tuple(int(v) for v in args.size.split("x")))
            config.device = "cpu"
            config.incremental = replace(
                config.incremental,
                **{k: type(getattr(config.incremental, k))(float(v)) for k, v in overrides.items()},
            )
            start = time.perf_counter()
            out = fit(config, scene, work / f"fit_{len(list(work.glob('fit_*.h5')))}.h5", depth=prior, track=tracked)
            wall = time.perf_counter() - start
            with h5py.File(out) as f:
                ate, rpe_r = scores(f["poses/c2w"][()], truth)
                psnr = float(np.mean(f["fit/test_psnr"][()]))
            print(f"| fit, {variant} | {ate:.4f} | {rpe_r:.3f} | {psnr:.2f} | {wall:.0f} |", flush=True)


if __name__ == "__main__":
    main()
