"""Tracking against ground truth: FBA (shipped weights), FBA with --features image, each with and without the
global bundle adjustment (``--no-global-ba``), and COLMAP.

Datasets: 300-frame synthetic corridor walks at 160x120 (30 m, 0.1 m per frame), one per ``--seeds`` value
(different layouts, textures and walks; a single walk's ATE hinges on a few hard frames), and a real TUM sequence
(default ../shared/data/tum_fr2_desk, 20 frames, at 320x240). FBA uses the weight-free geometric depth prior.
Columns: ATE after Sim(3) alignment (m and % of the ground-truth path), RPE over consecutive frames
(translation x100, rotation in degrees), frames/s of the whole tracking stage (features and the global
adjustment included), and frames flagged as failed (FBA: converged = False; COLMAP: not registered). On the
corridor, a last row runs FBA on the ground-truth depth (scaled to median 1 per frame, so the scale is still
fitted): the tracker's accuracy without the prior's error.
A summary gives each method's mean ATE % over the corridor seeds. ``--window N`` runs every FBA row with the
windowed bundle adjustment over N keyframes (``dpsr track --window``; default: the tracker's, 5; 0 turns it off).
Run: `make bench` or `.venv/bin/python benchmarks/track.py [--tum PATH] [--window N]`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stages.common import progress
from stages.common.artifacts import create_artifact, open_artifact
from stages.common.datasets import load_ground_truth
from stages.common.frames import FrameOptions
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth
from stages.evaluate.run import EvaluateConfig
from stages.evaluate.run import run as evaluate
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.config import FBAConfig, GlobalBAConfig, WindowConfig
from stages.track.run import TrackConfig
from stages.track.run import run as track

DEFAULT_TUM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum_fr2_desk"


def oracle_depth(
    frames_path: Path,
    options: FrameOptions,
    out: Path,
    distort: Callable[[np.ndarray], np.ndarray] | None = None,
    label: str = "oracle",
) -> Path:
    """A depth artifact holding the ground-truth inverse depth (optionally ``distort``-ed), scaled to median 1 per
    frame like a prior (so the tracker still has to fit every frame's scale): the tracker's accuracy without the
    prior's error, or with one kind of error only."""
    frames = options.load(frames_path)
    gt = load_ground_truth(frames_path)
    inv = np.stack([1.0 / np.maximum(gt.depth_m(k), 1e-3) for k in range(len(frames))])
    if distort is not None:
        inv = distort(inv)
    inv /= np.median(inv, axis=(1, 2), keepdims=True)
    with create_artifact(out, "depth", {"model": f"ground truth ({label})"}, frames=frames) as f:
        g = f.create_group("depth")
        g.create_dataset("inv_depth", data=inv.astype(np.float16))
        g.create_dataset("confidence", data=np.ones_like(inv, dtype=np.float16))
        g.attrs["model"] = "geometric"  # scale-only fit, as for the multi-view prior
    return out


def rows(
    name: str, frames: Path, work: Path, options: FrameOptions, fba: FBAConfig, oracle: bool = False
) -> list[tuple[str, float, str]]:
    """(method, ATE % of path, table row) for each method on one dataset."""
    prior = depth(DepthConfig(frames=options), frames, work / f"{name}_depth.h5")
    out = []
    tracker_only = GlobalBAConfig(corners=0)
    runs = [
        ("FBA (learned)", TrackConfig(method="fba", features="learned", frames=options, fba=fba), prior),
        (
            "FBA (learned), --no-global-ba",
            TrackConfig(method="fba", features="learned", frames=options, fba=fba, global_ba=tracker_only),
            prior,
        ),
        ("FBA (--features image)", TrackConfig(method="fba", features="image", frames=options, fba=fba), prior),
        (
            "FBA (--features image), --no-global-ba",
            TrackConfig(method="fba", features="image", frames=options, fba=fba, global_ba=tracker_only),
            prior,
        ),
        ("COLMAP", TrackConfig(method="colmap", frames=options), prior),
    ]
    if oracle:
        runs.append(
            (
                "FBA (learned), ground-truth depth",
                TrackConfig(method="fba", features="learned", frames=options, fba=fba),
                oracle_depth(frames, options, work / f"{name}_oracle.h5"),
            )
        )
    for label, config, depth_artifact in runs:
        tag = "".join(ch if ch.isalnum() else "_" for ch in label)
        artifact = track(config, frames, work / f"{name}_{tag}.h5", depth=depth_artifact)
        with open_artifact(artifact, "track") as (f, _):
            t = f["track"]
            n = len(f["poses/c2w"])
            failed = int((~t["converged"][()][1:]).sum()) if "converged" in t else n - int(t.attrs["n_registered"])
            carried = str(int(t["prior_carried"][()].sum())) if "prior_carried" in t else "-"
            fps = n / float(t.attrs["wall_s"])
        report = evaluate(EvaluateConfig(), frames, work / f"{name}_{tag}_report", poses=artifact)
        r = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
        out.append(
            (
                label,
                r["ate_percent_of_path"],
                f"| {name} | {label} | {r['ate']:.4f} | {r['ate_percent_of_path']:.2f} | {r['gt_path_length_m']:.1f} | "
                f"{r['rpe_trans_x100']:.3f} | {r['rpe_rot_deg']:.3f} | {fps:.1f} | {failed} of {n} | {carried} |",
            )
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tum", type=Path, default=DEFAULT_TUM)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated corridor seeds")
    parser.add_argument(
        "--window",
        type=int,
        default=WindowConfig().keyframes,
        help="FBA: dpsr track --window (0: no bundle adjustment)",
    )
    parser.add_argument(
        "--shape-gate", type=float, default=FBAConfig().shape_gate, help="FBA: dpsr track --shape-gate (0: off)"
    )
    args = parser.parse_args()
    progress.set_enabled(False)
    fba = FBAConfig(shape_gate=args.shape_gate, window=WindowConfig(keyframes=args.window))
    print(
        f"cores: {os.cpu_count()}; Sim(3) alignment; ATE % of the evaluated frames' ground-truth path; FBA --window "
        f"{args.window} "
        f"--shape-gate {args.shape_gate}; carried: frames whose prior failed the shape gate\n"
    )
    print(
        "| dataset | method | ATE (m) | ATE % path | path (m) | RPE_t x100 | RPE_r (deg) | frames/s | failed | "
        "carried |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    per_method: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for seed in [int(x) for x in args.seeds.split(",")]:
            scene = synth(
                SynthConfig(frames=args.frames, width=160, height=120, distance=args.frames * 0.1, seed=seed),
                work / f"corridor{seed}",
            )
            for label, ate_percent, line in rows(
                f"corridor seed {seed} 160x120", scene, work, FrameOptions(max_side=0), fba, oracle=True
            ):
                per_method.setdefault(label, []).append(ate_percent)
                print(line, flush=True)
        if args.tum.is_dir():
            for _, _, line in rows("tum_fr2_desk 320x240", args.tum, work, FrameOptions(max_side=320), fba):
                print(line, flush=True)
    print(f"\nMean ATE % of path over the corridor seeds ({args.seeds}):\n")
    print("| method | mean ATE % | per seed |")
    print("|---|---|---|")
    for label, values in per_method.items():
        print(f"| {label} | {np.mean(values):.2f} | {' / '.join(f'{v:.2f}' for v in values)} |")


if __name__ == "__main__":
    main()
