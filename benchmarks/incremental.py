"""Incremental joint learning on a long synthetic corridor: the paper's ablations, poses and memory.

Scene: `dpsr synth` corridor, N frames (default 150) at 96x72 over 30 m (0.2 m per frame), geometric prior,
FBA track (shipped weights). Rows: the full method (`--track`), `--single-field` (w/o ISR),
`--no-depth-loss`, and one field on poses fixed to COLMAP's (w COLMAP; only when COLMAP registers every
frame, else reported as not applicable). Columns: held-out PSNR / SSIM / LPIPS (every 10th frame, `dpsr
render` + `dpsr evaluate --render`); ATE and RPE of the refined poses and of the track they started from;
the number of fields; wall time and peak RSS of the fit (each fit runs as its own process). A last table
compares peak RSS of the full method on the first 50 frames and on all N.
Run: `.venv/bin/python benchmarks/incremental.py [--frames N]` (about an hour for N = 150 on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

DPSR = [sys.executable, "-m", "dpsr_cli.main", "-q"]


def run(args: list[str]) -> tuple[float, float]:
    """Run a dpsr command; return (wall s, peak RSS MiB) of its process."""
    start = time.perf_counter()
    proc = subprocess.Popen(DPSR + args, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"failed ({status}): dpsr {' '.join(args)}")
    return time.perf_counter() - start, usage.ru_maxrss / 1024


def metrics(report: Path) -> list[dict]:
    return [m["results"] for m in json.loads((report / "metrics.json").read_text())["methods"]]


def fmt(value, digits=3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def subset(scene: Path, n: int, out: Path) -> Path:
    """The first ``n`` frames of a synthetic scene, with their ground truth."""
    (out / "images").mkdir(parents=True)
    for name in sorted((scene / "images").iterdir())[:n]:
        shutil.copy(name, out / "images" / name.name)
    for extra in ("groundtruth.txt", "intrinsics.json", "rgb.txt", "depth.txt"):
        shutil.copy(scene / extra, out / extra)
    shutil.copytree(scene / "depth", out / "depth")
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=150)
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}, date: {time.strftime('%Y-%m-%d')}, frames: {args.frames} at 96x72, 30 m corridor\n")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = tmp / "scene"
        run(["synth", str(scene), "--frames", str(args.frames), "--size", "96x72", "--distance", str(0.2 * args.frames), "--seed", "0"])
        run(["depth", str(scene), "-o", str(tmp / "depth.h5")])
        track_s, _ = run(["track", str(scene), "--depth", str(tmp / "depth.h5"), "-o", str(tmp / "track.h5")])
        run(["track", str(scene), "--method", "colmap", "-o", str(tmp / "colmap.h5")])
        run(["evaluate", "--gt", str(scene), "--poses", str(tmp / "track.h5"), "-o", str(tmp / "rep_track")])
        track = metrics(tmp / "rep_track")[0]
        common = ["--depth", str(tmp / "depth.h5"), "--device", "cpu"]
        full_cost = (float("nan"), float("nan"))
        rows = {
            "Full": ["--track", str(tmp / "track.h5")],
            "w/o ISR (--single-field)": ["--track", str(tmp / "track.h5"), "--single-field"],
            "w/o Dep. (--no-depth-loss)": ["--track", str(tmp / "track.h5"), "--no-depth-loss"],
            "w COLMAP (fixed poses)": ["--poses", str(tmp / "colmap.h5")],
        }
        print(f"track input (FBA): ATE {track['ate']:.3f} m ({track['ate_percent_of_path']:.2f} % of path), "
              f"RPE_t x100 {track['rpe_trans_x100']:.3f}, RPE_r {track['rpe_rot_deg']:.3f} deg, {track_s:.0f} s\n")
        print("| variant | PSNR | SSIM | LPIPS | ATE (m) | ATE % | RPE_t x100 | RPE_r (deg) | fields | fit wall s | peak RSS MiB |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for k, (name, extra) in enumerate(rows.items()):
            out = tmp / f"fit{k}.h5"
            try:
                wall, rss = run(["fit", str(scene), *common, *extra, "-o", str(out)])
            except SystemExit as exc:
                print(f"| {name} | not applicable: {exc} |||||||||")
                continue
            run(["render", str(out), "-o", str(tmp / f"render{k}"), "--device", "cpu"])
            run(["evaluate", "--gt", str(scene), "--poses", str(out), "--render", str(tmp / f"render{k}" / "render.h5"), "-o", str(tmp / f"rep{k}")])
            poses, views = metrics(tmp / f"rep{k}")
            if k == 0:
                full_cost = (wall, rss)
            with h5py.File(out) as f:
                n_fields = int(f["fit"].attrs["n_fields"])
            print(f"| {name} | {fmt(views['psnr'], 2)} | {fmt(views['ssim'])} | {fmt(views['lpips'])} | {fmt(poses['ate'])} | "
                  f"{fmt(poses['ate_percent_of_path'], 2)} | {fmt(poses['rpe_trans_x100'])} | {fmt(poses['rpe_rot_deg'])} | {n_fields} | {wall:.0f} | {rss:.0f} |", flush=True)
        short = subset(scene, min(50, args.frames), tmp / "short")
        run(["depth", str(short), "-o", str(tmp / "short_depth.h5")])
        run(["track", str(short), "--depth", str(tmp / "short_depth.h5"), "-o", str(tmp / "short_track.h5")])
        wall50, rss50 = run(["fit", str(short), "--depth", str(tmp / "short_depth.h5"), "--track", str(tmp / "short_track.h5"), "--device", "cpu", "-o", str(tmp / "short_fit.h5")])
        print("\n| frames (full method) | fit wall s | peak RSS MiB |")
        print("|---|---|---|")
        print(f"| {min(50, args.frames)} | {wall50:.0f} | {rss50:.0f} |")
        print(f"| {args.frames} | {full_cost[0]:.0f} | {full_cost[1]:.0f} |")
        print(f"\npeak RSS ratio {args.frames} / {min(50, args.frames)} frames: {full_cost[1] / rss50:.2f} (target <= 1.3)")


if __name__ == "__main__":
    main()
