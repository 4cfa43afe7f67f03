"""How the FBA track's ATE responds to each kind of depth-prior error, in isolation.

On 300-frame synthetic corridor walks at 160x120 (30 m, as in benchmarks/track.py), FBA (shipped weights) tracks
on the ground-truth inverse depth, distorted one way at a time, then scaled to median 1 per frame like any prior
(so the tracker still fits every frame's scale):

- exact: no distortion (the tracker's own limit);
- compressed: inverse depth ** 0.8 (far depths too near and near ones too far, as the geometric prior does);
- noise: independent log-normal noise per pixel, 10 % (sigma of log inverse depth 0.1);
- outliers: 15 % of pixels off by a log-normal factor of sigma 0.5, the rest exact;

and, for comparison, on the geometric prior itself. Confidence is 1 for the distorted ground truth.
Run: `.venv/bin/python benchmarks/track_prior_errors.py [--seeds 0,1]`.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from functools import partial
from pathlib import Path

import numpy as np
from track import oracle_depth  # benchmarks/track.py, beside this script

from stages.common import progress
from stages.common.frames import FrameOptions
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth
from stages.evaluate.run import EvaluateConfig
from stages.evaluate.run import run as evaluate
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.run import TrackConfig
from stages.track.run import run as track


def distort(inv: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Ground-truth inverse depth with one kind of error."""
    if kind == "exact":
        return inv
    if kind == "compressed":
        return inv**0.8
    if kind == "noise":
        return inv * np.exp(rng.normal(0.0, 0.1, inv.shape))
    if kind == "outliers":
        return inv * np.where(rng.random(inv.shape) < 0.15, np.exp(rng.normal(0.0, 0.5, inv.shape)), 1.0)
    raise ValueError(kind)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--seeds", default="0,1", help="comma-separated corridor seeds")
    args = parser.parse_args()
    progress.set_enabled(False)
    seeds = [int(x) for x in args.seeds.split(",")]
    kinds = ["exact", "compressed", "noise", "outliers", "geometric prior"]
    results: dict[str, list[float]] = {k: [] for k in kinds}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for seed in seeds:
            scene = synth(
                SynthConfig(frames=args.frames, width=160, height=120, distance=args.frames * 0.1, seed=seed),
                work / f"corridor{seed}",
            )
            for kind in kinds:
                tag = kind.replace(" ", "_")
                if kind == "geometric prior":
                    prior = depth(DepthConfig(frames=FrameOptions(max_side=0)), scene, work / f"{seed}_{tag}.h5")
                else:
                    prior = oracle_depth(
                        scene,
                        FrameOptions(max_side=0),
                        work / f"{seed}_{tag}.h5",
                        partial(distort, kind=kind, rng=np.random.default_rng(seed)),
                        kind,
                    )
                artifact = track(
                    TrackConfig(frames=FrameOptions(max_side=0)), scene, work / f"{seed}_{tag}_track.h5", depth=prior
                )
                report = evaluate(EvaluateConfig(), scene, work / f"{seed}_{tag}_report", poses=artifact)
                r = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
                results[kind].append(r["ate_percent_of_path"])
    print(f"FBA (learned) ATE % of path on {args.frames}-frame corridors, seeds {args.seeds}\n")
    print("| depth given to the tracker | mean ATE % | per seed |")
    print("|---|---|---|")
    for kind in kinds:
        values = results[kind]
        print(f"| {kind} | {np.mean(values):.2f} | {' / '.join(f'{v:.2f}' for v in values)} |")


if __name__ == "__main__":
    main()
