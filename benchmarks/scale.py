"""How time and memory grow with the length of a video: a synthetic walk of 100, 300 and 1,000 frames through
depth -> track -> fit (``--preset fast``, 96x72).

    python benchmarks/scale.py [--frames 100,300,1000] [--stages depth,track,fit] [--size 160x120] [--work DIR]

Each stage runs as the CLI in its own process; its wall time and peak resident memory (the process's own
``ru_maxrss``) are printed per stage, with the time per frame, and the ratios of the longest walk to the shortest.
The walk covers 0.2 m per frame (1,000 frames: 200 m), so every length sees the same kind of scene.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WRAPPER = r"""
import json, resource, sys
from dpsr_cli.main import app
try:
    app(sys.argv[1:], prog_name="dpsr")
    code = 0
except SystemExit as exit:
    code = exit.code or 0
print("DPSR_SCALE " + json.dumps({"code": code, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
sys.exit(code)
"""
METRES_PER_FRAME = 0.2


def _stage(args: list[str]) -> tuple[float, float]:
    """Run one ``dpsr`` command; return its wall time (s) and peak RSS (MB)."""
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", WRAPPER, "-q", *args], capture_output=True, text=True)
    wall = time.perf_counter() - start
    line = next((x for x in result.stdout.splitlines() if x.startswith("DPSR_SCALE ")), None)
    if result.returncode != 0 or line is None:
        raise SystemExit(f"dpsr {' '.join(args)} failed:\n{result.stderr[-2000:]}")
    return wall, json.loads(line.split(" ", 1)[1])["rss_mb"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", default="100,300,1000", help="comma-separated walk lengths, in frames")
    parser.add_argument("--size", default="160x120", help="frame size of the synthetic walk")
    parser.add_argument("--fit-size", default="96x72", help="working size of the fit")
    parser.add_argument("--stages", default="depth,track,fit", help="comma-separated stages to run, in order")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None, help="keep scenes and artifacts here")
    args = parser.parse_args()
    lengths = [int(n) for n in args.frames.split(",")]
    rows: dict[tuple[int, str], tuple[float, float]] = {}
    print(f"synthetic corridor walk, {METRES_PER_FRAME} m per frame, frames {args.size}, fit {args.fit_size} fast\n")
    print("| frames | stage | wall (s) | s / frame | peak RSS (MB) |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        for n in lengths:
            scene, out = work / f"walk{n}", work / f"walk{n}_out"
            out.mkdir(parents=True, exist_ok=True)
            for name in {"track", "fit"} & set(args.stages.split(",")):  # they refuse to overwrite; measure afresh
                (out / f"{name}.h5").unlink(missing_ok=True)
            if not scene.is_dir():
                synth = ["synth", str(scene), "--frames", str(n), "--size", args.size, "--seed", str(args.seed)]
                _stage([*synth, "--distance", str(METRES_PER_FRAME * n)])
            stages = {
                "depth": ["depth", str(scene), "--max-side", "0", "-o", str(out / "depth.h5"), "--overwrite"],
                "track": ["track", str(scene), "--max-side", "0", "--depth", str(out / "depth.h5")],
                "fit": ["fit", str(scene), "--track", str(out / "track.h5"), "--depth", str(out / "depth.h5")],
            }
            stages["track"] += ["-o", str(out / "track.h5")]
            stages["fit"] += ["--preset", "fast", "--size", args.fit_size, "--seed", str(args.seed)]
            stages["fit"] += ["--device", "cpu", "-o", str(out / "fit.h5")]
            for name in args.stages.split(","):
                wall, rss = rows[(n, name)] = _stage(stages[name])
                print(f"| {n} | {name} | {wall:.1f} | {wall / n:.3f} | {rss:.0f} |", flush=True)
    if len(lengths) > 1:
        short, long = min(lengths), max(lengths)
        print(f"\n| stage | time per frame, {long} / {short} frames | peak RSS, {long} / {short} frames |")
        print("|---|---|---|")
        for name in args.stages.split(","):
            (ws, rs), (wl, rl) = rows[(short, name)], rows[(long, name)]
            print(f"| {name} | {(wl / long) / (ws / short):.2f} | {rl / rs:.2f} |")


if __name__ == "__main__":
    main()
