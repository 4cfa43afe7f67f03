"""Tracking real hand-held motion: the default chain (geometric depth prior, FBA track) beside COLMAP.

Datasets: TUM fr1/rpy (the 300 shared frames: hand-held, turning about all axes, 30 Hz, JPEG with distortion),
TUM fr2/desk (20 frames, slow translation), and synthetic ``dpsr synth --motion handheld`` (300 frames, 30 Hz,
corridor) and ``--motion orbit`` (40 frames round an object, rooms), seeds ``--seeds``, and walks of 15 m in the
other scenes (``rooms``, ``outdoor``) at 35, 50 and 70 degrees of horizontal field of view. No ground truth goes
into the chain. Columns: ATE after Sim(3) alignment (m, % of the ground-truth path, and over the score of a
trajectory collapsed to one point: the RMS distance of the true camera centres from their mean), RPE over
consecutive frames (translation x100 in ground-truth units, rotation in degrees), the frame states (tracked /
rotation-only / lost; COLMAP: registered / not; in brackets, the frames whose translation the global adjustment
leaves undetermined: step uncertainty above 1), frames/s of the track stage, and the depth prior's Abs Rel
(median scaling) against the ground-truth depth (Kinect for TUM) beside a constant depth's, with the share of
frames whose prior has any confidence.
Run: `.venv/bin/python benchmarks/real_footage.py [--seeds 0,1,2] [--skip-colmap] [--only NAME,...] [--work DIR]`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from stages.common import progress
from stages.common.artifacts import open_artifact
from stages.common.datasets import load_ground_truth
from stages.common.errors import DpsrInputError
from stages.common.frames import FrameOptions
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth
from stages.evaluate.depth import evaluate_depth, inverse_to_depth
from stages.evaluate.run import EvaluateConfig
from stages.evaluate.run import run as evaluate
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.run import TrackConfig
from stages.track.run import run as track

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def depth_scores(frames_path: Path, artifact: Path) -> str:
    """``Abs Rel prior / constant (share of frames with confidence)`` on the frames with ground-truth depth."""
    gt = load_ground_truth(frames_path)
    with open_artifact(artifact, "depth") as (f, header):
        inv = f["depth/inv_depth"][()].astype(np.float32)
        confident = float((f["depth/confidence"][()].reshape(len(inv), -1).max(1) > 0).mean())
    index = gt.match(header.frame_names)
    scored = [(name, x, gt.depth_m(int(i))) for name, x, i in zip(header.frame_names, inv, index) if i >= 0]
    scored = [(name, x, t) for name, x, t in scored if t is not None]
    if not scored:
        return f"no ground-truth depth ({100 * confident:.0f} %)"
    names, priors, truths = zip(*scored)
    prior = evaluate_depth(
        "prior", list(names), [inverse_to_depth(x, t.shape) for x, t in zip(priors, truths)], list(truths), "median"
    )
    constant = evaluate_depth("constant", list(names), [np.ones_like(t) for t in truths], list(truths), "median")
    return f"{prior.mean('abs_rel'):.3f} / {constant.mean('abs_rel'):.3f} ({100 * confident:.0f} %)"


def collapsed_ate(gt_c2w: np.ndarray) -> float:
    centres = gt_c2w[:, :3, 3]
    return float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean()))


def rows(name: str, frames_path: Path, work: Path, options: FrameOptions, colmap: bool) -> list[str]:
    start = time.perf_counter()
    prior = depth(DepthConfig(frames=options), frames_path, work / f"{name}_depth.h5")
    depth_wall = time.perf_counter() - start
    scores = depth_scores(frames_path, prior)
    collapsed = collapsed_ate(load_ground_truth(frames_path).c2w)
    out = []
    methods = [("FBA", TrackConfig(frames=options))] + (
        [("COLMAP", TrackConfig(method="colmap", frames=options))] if colmap else []
    )
    for label, config in methods:
        artifact = work / f"{name}_{label}.h5"
        try:
            track(config, frames_path, artifact, depth=prior)
        except Exception as error:  # a failed method is a result: say so in its row
            out.append(f"| {name} | {label} | failed: {str(error).splitlines()[0][:80]} | | | | | | | | |")
            continue
        with open_artifact(artifact, "track") as (f, _):
            t = f["track"]
            n = len(f["poses/c2w"])
            if "state" in t:
                state = t["state"][()]
                states = " / ".join(str(int((state == k).sum())) for k in range(3))
                if "n_translation_undetermined" in t.attrs:
                    states += f" ({int(t.attrs['n_translation_undetermined'])} undetermined)"
            else:
                registered = int(t.attrs["n_registered"])
                states = f"{registered} / - / {n - registered}"
            fps = n / float(t.attrs["wall_s"])
        try:
            report = evaluate(EvaluateConfig(), frames_path, work / f"{name}_{label}_report", poses=artifact)
        except DpsrInputError:
            # Every centre at one point (a camera turning in place: rotation-only poses) has no Sim(3)
            # alignment; the rotations are still scored, by RPE, which needs none.
            report = evaluate(
                EvaluateConfig(align="none"), frames_path, work / f"{name}_{label}_report", poses=artifact
            )
            r = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
            out.append(
                f"| {name} | {label} | no ATE: all centres at one point | | | | {r['rpe_rot_deg']:.3f} | {states} | "
                f"{fps:.1f} | {scores if label == 'FBA' else ''} | {depth_wall if label == 'FBA' else 0:.0f} |"
            )
            continue
        r = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
        if r.get("ate") is None:
            out.append(
                f"| {name} | {label} | no ATE: {r.get('note', 'too few registered frames')} | | | | | {states} | "
                f"{fps:.1f} | | |"
            )
            continue
        out.append(
            f"| {name} | {label} | {r['ate']:.4f} | {r['ate_percent_of_path']:.2f} | {r['ate'] / collapsed:.2f} | "
            f"{r['rpe_trans_x100']:.3f} | {r['rpe_rot_deg']:.3f} | {states} | {fps:.1f} | "
            f"{scores if label == 'FBA' else ''} | {depth_wall if label == 'FBA' else 0:.0f} |"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds of the synthetic motions")
    parser.add_argument("--skip-colmap", action="store_true", help="FBA rows only")
    parser.add_argument("--only", default="", help="comma-separated dataset names to run (default: all)")
    parser.add_argument(
        "--work",
        type=Path,
        default=None,
        help="keep the scenes and artifacts in this folder (default: a temporary one)",
    )
    args = parser.parse_args()
    progress.set_enabled(False)
    print(
        f"cores: {os.cpu_count()}; Sim(3) alignment; states: tracked / rotation-only / lost (COLMAP: registered / - "
        "/ not)\n"
    )
    print(
        "| dataset | method | ATE (m) | ATE % path | ATE / collapsed | RPE_t x100 | RPE_r (deg) | states | frames/s | "
        "depth Abs Rel prior / constant (frames with confidence) | depth s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    wanted = set(filter(None, args.only.split(",")))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        datasets: list[tuple[str, Path | SynthConfig, FrameOptions]] = [
            ("tum_fr1_rpy", SHARED / "tum_fr1_rpy", FrameOptions(max_side=320)),
            ("tum_fr2_desk", SHARED / "tum_fr2_desk", FrameOptions(max_side=320)),
        ]
        for seed in [int(s) for s in args.seeds.split(",")]:
            datasets.append(
                (
                    f"handheld{seed}",
                    SynthConfig(scene="corridor", motion="handheld", frames=300, width=160, height=120, seed=seed),
                    FrameOptions(max_side=0),
                )
            )
            datasets.append(
                (
                    f"orbit{seed}",
                    SynthConfig(scene="rooms", motion="orbit", frames=40, width=160, height=120, seed=seed),
                    FrameOptions(max_side=0),
                )
            )
        for scene in ("rooms", "outdoor"):  # other scenes and lenses: walks of 15 m
            for fov in (35, 50, 70):
                datasets.append(
                    (
                        f"{scene}_fov{fov}",
                        SynthConfig(scene=scene, frames=150, width=160, height=120, distance=15.0, fov=fov),
                        FrameOptions(max_side=0),
                    )
                )
        for name, source, options in datasets:
            if wanted and name not in wanted:
                continue
            if isinstance(source, SynthConfig):
                source = work / name if (work / name).is_dir() else synth(source, work / name)
            elif not source.is_dir():
                print(f"| {name} | - | missing: {source} | | | | | | | | |")
                continue
            for line in rows(name, source, work, options, not args.skip_colmap):
                print(line, flush=True)


if __name__ == "__main__":
    main()
