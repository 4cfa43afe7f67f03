"""Synthetic-scene rendering speed: frames per second of `dpsr synth` per scene and size.

Target (issue 2): at least 20 frames/s at 160x120 with 2x2 supersampling on 2 cores.
Run: `make bench` or `.venv/bin/python benchmarks/synth_speed.py [--frames N]`.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from stages.common import progress
from stages.synth.run import SynthConfig, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    progress.set_enabled(False)
    print(f"cores: {os.cpu_count()}, frames per run: {args.frames}, supersample 2x2\n")
    print("| scene | size | wall s (incl. layout) | frames/s |")
    print("|---|---|---|---|")
    for scene in ("corridor", "rooms", "outdoor"):
        for width, height in ((160, 120), (320, 240)):
            with tempfile.TemporaryDirectory() as tmp:
                start = time.perf_counter()
                run(SynthConfig(scene=scene, frames=args.frames, width=width, height=height), Path(tmp) / "scene")
                wall = time.perf_counter() - start
            print(f"| {scene} | {width}x{height} | {wall:.1f} | {args.frames / wall:.1f} |")


if __name__ == "__main__":
    main()
