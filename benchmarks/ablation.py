"""The paper's ablation table and its pose / view tables, on a synthetic corridor and on a real TUM sequence.

Per dataset: the geometric depth prior, the FBA track (shipped weights), the `--features image` track and
COLMAP, then one fit per row, each run as its own process (wall time and peak RSS of the fit process):

- Full: `dpsr fit --track track.h5` (incremental local fields, joint pose refinement, every loss);
- w/o Dep.: `--no-depth-loss`;
- w/o ISR: `--single-field` (one field, no new field at the bound);
- w/o FBA: the track from `--features image` (classical direct alignment) and `--no-fba-loss`;
- w appearance: `--appearance` (a per-frame colour transform; off in Full, see docs/fit.md);
- w COLMAP: `--track colmap.h5 --freeze-poses` (local fields on COLMAP's fixed poses);
- and, poses only, the FBA track, the image track and COLMAP alone.

Views: held-out PSNR / SSIM / LPIPS (every 10th frame; `dpsr render` + `dpsr evaluate --render`). Poses: ATE
(Sim(3) RMSE, metres and % of path), RPE_t x100 and RPE_r (degrees) over consecutive frames, the paper's
(NoPe-NeRF / LocalRF) convention. Depth: Abs Rel with per-frame median scaling, of the prior and of the fit's
refined depth. On the corridor a last table compares the full method's peak RSS on the first 50 frames and on
all of them.

Run: `.venv/bin/python benchmarks/ablation.py [--preset fast|default] [--frames 150] [--tum PATH ...] [--rows ...]
[--work DIR]`. `--frames 0` skips the corridor; `--tum` takes one or more TUM folders; `--work` keeps every
artifact there. It prints markdown and writes it to benchmarks/results/ablation_<preset>.md.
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

ROOT = Path(__file__).resolve().parents[1]
DPSR = [sys.executable, "-m", "dpsr_cli.main", "-q"]
ROWS = ("Full", "w/o Dep.", "w/o ISR", "w/o FBA", "w appearance", "w COLMAP")


def run(args: list[str]) -> tuple[float, float]:
    """Run a dpsr command; return (wall s, peak RSS MiB) of its process."""
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(DPSR + [str(a) for a in args], stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        if status != 0:
            err.seek(0)
            lines = [line.strip() for line in err.read().splitlines() if line.strip()]
            raise RuntimeError(f"`dpsr {args[0]}` failed: {lines[-1] if lines else status}")
    return time.perf_counter() - start, usage.ru_maxrss / 1024


def methods(report: Path) -> list[dict]:
    return [
        m["results"] | {"name": m["method_name"]} for m in json.loads((report / "metrics.json").read_text())["methods"]
    ]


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


class Dataset:
    """One dataset's shared inputs (depth, tracks, COLMAP) and its fits."""

    def __init__(self, name: str, scene: Path, work: Path, size: str, preset: str) -> None:
        self.name, self.scene, self.work, self.size, self.preset = name, scene, work, size, preset
        self.prior_abs_rel: float | None = None  # set by prepare() where the ground truth has depth

    def prepare(self) -> dict[str, dict]:
        w, s = self.work, self.scene
        run(["depth", s, "-o", w / "depth.h5"])
        try:  # ground-truth depth is optional (a TUM folder may come without depth/)
            run(["evaluate", "--gt", s, "--depth", w / "depth.h5", "-o", w / "rep_depth"])
            self.prior_abs_rel = methods(w / "rep_depth")[0]["depth_median_abs_rel"]
        except RuntimeError as exc:
            print(f"  no depth evaluation: {exc}", file=sys.stderr)
        tracks = {}
        for key, extra in (("track", []), ("track_image", ["--features", "image"])):
            wall, _ = run(["track", s, "--depth", w / "depth.h5", *extra, "-o", w / f"{key}.h5"])
            run(["evaluate", "--gt", s, "--poses", w / f"{key}.h5", "-o", w / f"rep_{key}"])
            tracks[key] = methods(w / f"rep_{key}")[0] | {"wall": wall}
        try:
            wall, _ = run(["track", s, "--method", "colmap", "-o", w / "colmap.h5"])
            run(["evaluate", "--gt", s, "--poses", w / "colmap.h5", "-o", w / "rep_colmap"])
            tracks["colmap"] = methods(w / "rep_colmap")[0] | {"wall": wall}
        except RuntimeError as exc:
            print(f"  COLMAP failed: {exc}", file=sys.stderr)
        return tracks

    def fit_args(self, row: str) -> list | None:
        w = self.work
        base = ["--depth", w / "depth.h5", "--preset", self.preset, "--size", self.size, "--device", "cpu"]
        if row == "w COLMAP":
            return None if not (w / "colmap.h5").exists() else base + ["--track", w / "colmap.h5", "--freeze-poses"]
        track = w / ("track_image.h5" if row == "w/o FBA" else "track.h5")
        extra = {
            "Full": [],
            "w/o Dep.": ["--no-depth-loss"],
            "w/o ISR": ["--single-field"],
            "w/o FBA": ["--no-fba-loss"],
            "w appearance": ["--appearance"],
        }[row]
        return base + ["--track", track, *extra]

    def fit(self, row: str, args: list) -> dict:
        w, key = self.work, row.replace("/", "").replace(" ", "_").replace(".", "")
        out = w / f"fit_{key}.h5"
        wall, rss = run(["fit", self.scene, *args, "-o", out])
        run(["render", out, "-o", w / f"render_{key}", "--device", "cpu"])
        depth = ["--depth", out] if self.prior_abs_rel is not None else []
        run(
            [
                "evaluate",
                "--gt",
                self.scene,
                "--poses",
                out,
                "--render",
                w / f"render_{key}" / "render.h5",
                *depth,
                "-o",
                w / f"rep_{key}",
            ]
        )
        found = {m["name"].split(" ")[0]: m for m in methods(w / f"rep_{key}")}
        poses, views = found["fit:incremental"], found["views"]
        refined = found.get("depth:", {}).get("depth_median_abs_rel")
        with h5py.File(out) as f:
            fields = int(f["fit"].attrs["n_fields"])
        return {**poses, **views, "refined_abs_rel": refined, "wall": wall, "rss": rss, "fields": fields}


def table(name: str, tracks: dict, rows: dict[str, dict | str], prior_abs_rel: float) -> list[str]:
    lines = [
        f"### {name}\n",
        "| method | PSNR | SSIM | LPIPS | ATE (m) | ATE % | RPE_r (deg) | RPE_t x100 | Abs Rel prior | Abs Rel "
        "refined | fields | fit wall s | fit peak RSS MiB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row, r in rows.items():
        if isinstance(r, str):
            lines.append(f"| {row} | {r} |||||||||||| ")
            continue
        lines.append(
            f"| {row} | {fmt(r['psnr'], 2)} | {fmt(r['ssim'])} | {fmt(r['lpips'])} | {fmt(r['ate'])} | "
            f"{fmt(r['ate_percent_of_path'], 2)} | "
            f"{fmt(r['rpe_rot_deg'])} | {fmt(r['rpe_trans_x100'])} | {fmt(prior_abs_rel)} | "
            f"{fmt(r['refined_abs_rel'])} | {r['fields']} | "
            f"{r['wall']:.0f} | {r['rss']:.0f} |"
        )
    labels = {
        "track": "FBA track alone (fit input)",
        "track_image": "image-feature track alone",
        "colmap": "COLMAP alone",
    }
    for key, t in tracks.items():
        lines.append(
            f"| {labels[key]} | - | - | - | {fmt(t['ate'])} | {fmt(t['ate_percent_of_path'], 2)} | "
            f"{fmt(t['rpe_rot_deg'])} | "
            f"{fmt(t['rpe_trans_x100'])} | - | - | - | {t['wall']:.0f} (track) | - |"
        )
    return lines + [""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fast", choices=("fast", "default", "quality"))
    parser.add_argument("--frames", type=int, default=150, help="corridor frames (0.2 m apart; 0 skips it)")
    parser.add_argument(
        "--tum",
        nargs="*",
        default=[str(ROOT.parent / "shared" / "data" / "tum_fr2_desk")],
        help="TUM RGB-D folders (none to skip)",
    )
    parser.add_argument("--work", type=Path, default=None, help="keep the artifacts in this folder [a temporary one]")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--no-memory", action="store_true", help="skip the 50-frame peak-RSS comparison")
    parser.add_argument(
        "--out", type=Path, default=None, help="markdown file [benchmarks/results/ablation_<preset>.md]"
    )
    args = parser.parse_args()
    out_md = args.out or ROOT / "benchmarks" / "results" / f"ablation_{args.preset}.md"
    header = [
        f"# Ablation (`--preset {args.preset}`)\n",
        f"Command: `.venv/bin/python benchmarks/ablation.py {' '.join(sys.argv[1:])}`  ",
        f"Machine: {os.cpu_count()} cores, CPU only; date {time.strftime('%Y-%m-%d')}.  ",
        "Columns: held-out PSNR (dB) / SSIM / LPIPS (AlexNet) on every 10th frame; ATE = Sim(3) RMSE of camera "
        "centres; "
        "RPE over consecutive frames (RPE_t in ground-truth units x 100); Abs Rel with per-frame median scaling. "
        "Fit wall time and peak RSS are those of the `dpsr fit` process.\n",
    ]
    print("\n".join(header), flush=True)
    lines = list(header)
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.work or Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        datasets = []
        scene = tmp / "corridor"
        if args.frames > 0:
            run(
                [
                    "synth",
                    scene,
                    "--frames",
                    args.frames,
                    "--size",
                    "320x240",
                    "--distance",
                    0.2 * args.frames,
                    "--seed",
                    "0",
                ]
            )
            datasets.append(
                Dataset(
                    f"Synthetic corridor: {args.frames} frames, {0.2 * args.frames:.0f} m, fit at 96x72",
                    scene,
                    tmp / "c",
                    "96x72",
                    args.preset,
                )
            )
        for tum in map(Path, args.tum):
            if not tum.is_dir():
                raise SystemExit(f"error: {tum} is not a folder")
            datasets.append(
                Dataset(
                    f"TUM {tum.name} (real, undistorted on load), fit at 128x96",
                    tum,
                    tmp / f"t_{tum.name}",
                    "128x96",
                    args.preset,
                )
            )
        full_cost = None
        for data in datasets:
            data.work.mkdir(exist_ok=True)
            tracks = data.prepare()
            rows: dict[str, dict | str] = {}
            for row in args.rows:
                fit_args = data.fit_args(row)
                try:
                    rows[row] = (
                        "not applicable: COLMAP did not produce a track"
                        if fit_args is None
                        else data.fit(row, fit_args)
                    )
                except RuntimeError as exc:
                    rows[row] = f"failed: {exc}"
                print(f"  {data.name}: {row} done", file=sys.stderr, flush=True)
            if data is datasets[0] and args.frames > 0 and isinstance(rows.get("Full"), dict):
                full_cost = rows["Full"]
            block = table(data.name, tracks, rows, data.prior_abs_rel)
            print("\n".join(block), flush=True)
            lines += block
        if full_cost is not None and not args.no_memory and args.frames > 50:
            short = subset(scene, 50, tmp / "short")
            data = Dataset("short", short, tmp / "s", "96x72", args.preset)
            data.work.mkdir(exist_ok=True)
            run(["depth", short, "-o", data.work / "depth.h5"])
            run(["track", short, "--depth", data.work / "depth.h5", "-o", data.work / "track.h5"])
            wall50, rss50 = run(["fit", short, *data.fit_args("Full"), "-o", data.work / "fit.h5"])
            block = [
                "### Memory of the full method against sequence length (corridor)\n",
                "| frames | fit wall s | fit peak RSS MiB |",
                "|---|---|---|",
                f"| 50 | {wall50:.0f} | {rss50:.0f} |",
                f"| {args.frames} | {full_cost['wall']:.0f} | {full_cost['rss']:.0f} |",
                "",
                f"Peak RSS ratio {args.frames} / 50 frames: {full_cost['rss'] / rss50:.2f} (target <= 1.3).",
                "",
            ]
            print("\n".join(block), flush=True)
            lines += block
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(lines) + "\n")
    print(f"written to {out_md}")


if __name__ == "__main__":
    main()
