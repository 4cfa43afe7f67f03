"""The COLMAP baseline against ground truth: registered share, ATE, RPE and wall time.

Datasets: a synthetic 200-frame corridor walk (the whole 120 m path) at 160x120 and 320x240, and a real TUM
sequence given by path (default: ../shared/data/tum_fr2_desk, 20 frames, distortion removed on load).
Run: `make bench` or `.venv/bin/python benchmarks/colmap_baseline.py [--tum PATH] [--frames N]`.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
from pathlib import Path

from stages.common import progress
from stages.common.frames import FrameOptions
from stages.evaluate.run import EvaluateConfig
from stages.evaluate.run import run as evaluate
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.run import TrackConfig
from stages.track.run import run as track

DEFAULT_TUM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum_fr2_desk"


def row(name: str, frames: Path, gt: Path, work: Path, frame_options: FrameOptions) -> str:
    import json

    artifact = track(TrackConfig(method="colmap", frames=frame_options), frames, work / f"{name}.h5")
    report = evaluate(EvaluateConfig(), gt, work / f"{name}_report", poses=artifact)
    r = json.loads((report / "metrics.json").read_text())["methods"][0]["results"]
    per_m = "n/a" if r["rpe_trans_per_m"] is None else f"{r['rpe_trans_per_m']:.4f}"
    return (
        f"| {name} | {r['n_frames']} | {100 * r['registered_share']:.1f} % | {r['ate']:.4f} | "
        f"{r['ate_percent_of_path']:.3f} | "
        f"{r['gt_path_length_m']:.1f} | {r['rpe_trans_x100']:.3f} | {r['rpe_rot_deg']:.3f} | {per_m} | "
        f"{r['wall_s']:.1f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--tum", type=Path, default=DEFAULT_TUM)
    args = parser.parse_args()
    progress.set_enabled(False)
    print(f"cores: {os.cpu_count()}; Sim(3) alignment; ATE in m and % of the registered frames' ground-truth path;")
    print(
        "RPE over consecutive registered frames: translation x100 (m), rotation in degrees; RPE_t/m over pairs 1 m "
        "apart\n"
    )
    print(
        "| dataset | frames | registered | ATE (m) | ATE % path | path (m) | RPE_t x100 | RPE_r (deg) | RPE_t/m | "
        "wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for width, height in ((160, 120), (320, 240)):
            scene = synth(SynthConfig(frames=args.frames, width=width, height=height), work / f"corridor{width}")
            print(row(f"corridor {width}x{height}", scene, scene, work, FrameOptions(max_side=0)), flush=True)
        if args.tum.is_dir():
            print(row("tum_fr2_desk 320x240", args.tum, args.tum, work, FrameOptions(max_side=320)), flush=True)
            print(row("tum_fr2_desk 640x480", args.tum, args.tum, work, FrameOptions(max_side=0)), flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS of this process: {peak:.0f} MiB")


if __name__ == "__main__":
    main()
