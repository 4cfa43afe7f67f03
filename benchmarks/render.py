"""Time ``dpsr render``'s per-view work on a fit artifact, side by side against another checkout of dpsr.

    python benchmarks/render.py demo/out/fit.h5 --baseline /tmp/dpsr-base [--views 10] [--threads 2]
        [--baseline-fit fit_for_the_baseline.h5]

Each tree renders the same views (the fit's held-out frames first, then train frames) through its own
``stages.render.run.read_scene`` and ``render_image``, in its own subprocess, one after the other on the same
machine, alternating between the trees ``--repeats`` times (timings on a shared machine drift); the first view
of each run is a warm-up and is not timed. The images of the baseline are the reference: the table gives each
tree's median seconds per view over its runs (and the fastest run's), its speed-up, the same for CPU time (all
threads; on a virtual machine whose cores are taken by others, steal time, it is the steadier of the two), and
the PSNR of its images against the baseline's (identical images score inf). ``--baseline-fit`` gives the baseline
its own copy of the artifact (the same fields, with config options the older code does not know removed).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

WORKER = r"""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(int(sys.argv[4]))
from stages.render.run import read_scene
from stages.common.radiance.volume import render_image
scene = read_scene(sys.argv[1])
views = json.loads(sys.argv[2])
K = torch.as_tensor(scene.intrinsics.as_array(), dtype=torch.float32)
images, times, cpu_times = [], [], []
for n, i in enumerate([views[0], *views]):
    field = scene.fields[scene.candidates(i)[0]]
    c2w = torch.as_tensor(scene.c2w[i], dtype=torch.float32)
    start, cpu_start = time.perf_counter(), time.process_time()
    rgb = render_image(field, K, c2w, scene.width, scene.height, scene.sampling)["rgb"]
    if n:
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - cpu_start)
        images.append(rgb.numpy())
np.save(sys.argv[3], np.stack(images))
print(json.dumps({"s_per_view": float(np.median(times)), "cpu_s_per_view": float(np.median(cpu_times)),
                  "size": [scene.width, scene.height]}))
"""


def _commit(tree: Path) -> str:
    result = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "-uno"], capture_output=True, text=True)
    return (result.stdout.strip() or "?") + (" + changes" if dirty.stdout.strip() else "")


def _render(tree: Path, fit: Path, views: list[int], out: Path, threads: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    args = [sys.executable, "-c", WORKER, str(fit), json.dumps(views), str(out), str(threads)]
    result = subprocess.run(args, cwd=tree, env=env, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def _views(fit: Path, count: int) -> list[int]:
    import h5py

    with h5py.File(fit) as f:
        test = f["fit/test"][()].astype(bool)
    held, train = np.nonzero(test)[0].tolist(), np.nonzero(~test)[0].tolist()
    return [*held, *train[:: max(1, len(train) // count)]][:count]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("fit", type=Path, help="a fit artifact")
    parser.add_argument("--baseline", type=Path, required=True, help="another dpsr checkout (the reference)")
    parser.add_argument("--baseline-fit", type=Path, help="the artifact the baseline renders (default: fit)")
    parser.add_argument("--views", type=int, default=10, help="views timed")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each tree, alternating")
    args = parser.parse_args()
    here = Path(__file__).resolve().parents[1]
    views = _views(args.fit.resolve(), args.views)
    trees = {"baseline": args.baseline.resolve(), "this tree": here}
    fits = {"baseline": (args.baseline_fit or args.fit).resolve(), "this tree": args.fit.resolve()}
    timings: dict[str, list[float]] = {name: [] for name in trees}
    cpu_timings: dict[str, list[float]] = {name: [] for name in trees}
    images: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for name, tree in trees.items():
                out = Path(tmp) / f"{name.replace(' ', '_')}.npy"
                result = _render(tree, fits[name], views, out, args.threads)
                timings[name].append(result["s_per_view"])
                cpu_timings[name].append(result["cpu_s_per_view"])
                images[name] = np.load(out)
                size = result["size"]
    print(f"fit: {args.fit}; {len(views)} views at {size[0]}x{size[1]}; {args.threads} threads; {args.repeats} runs\n")
    print(
        "| code | commit | s / view (median of runs) | fastest run | speed-up | CPU s / view | CPU speed-up "
        "| PSNR against the baseline (dB) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    base, cpu_base = float(np.median(timings["baseline"])), float(np.median(cpu_timings["baseline"]))
    for name, tree in trees.items():
        mse = float(np.mean((images[name] - images["baseline"]) ** 2))
        psnr = "inf" if mse == 0 else f"{10 * np.log10(1.0 / mse):.1f}"
        median, cpu = float(np.median(timings[name])), float(np.median(cpu_timings[name]))
        print(
            f"| {name} | {_commit(tree)} | {median:.3f} | {min(timings[name]):.3f} | {base / median:.2f}x "
            f"| {cpu:.3f} | {cpu_base / cpu:.2f}x | {psnr} |"
        )


if __name__ == "__main__":
    main()
