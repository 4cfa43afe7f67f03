"""Writes ``metrics.json`` (shaped like nerfstudio's ``ns-eval`` output), ``report.md`` and plots."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..common.atomic import write_bytes_atomic, write_text_atomic
from .depth import DepthEvaluation
from .html import Gallery, psnr_png, trajectory_png, write_html
from .poses import PoseEvaluation

CONVENTIONS = {
    "ate": "RMSE of camera-centre error after alignment (Sim(3) unless stated), ground-truth units (m)",
    "ate_percent_of_path": "ATE RMSE / ground-truth path length x 100",
    "rpe_trans_x100": "mean translational RPE over consecutive frames, ground-truth units x 100 (NoPe-NeRF/LocalRF)",
    "rpe_rot_deg": "mean rotational RPE over consecutive frames, degrees",
    "rpe_trans_per_m": "mean translational RPE over all pairs 1 m apart (m per m)",
    "depth": "abs_rel, sq_rel (m), l1 (m), rmse (m); the report shows l1 and rmse in cm",
    "views": "PSNR (dB), SSIM (Gaussian 11, sigma 1.5), LPIPS (AlexNet v0.1) on held-out frames",
}


@dataclass
class MethodReport:
    """Everything evaluated for one method."""

    method: str
    inputs: dict[str, str]
    poses: PoseEvaluation | None = None
    depth: list[DepthEvaluation] = field(default_factory=list)
    views: dict[str, list[float]] | None = None  # metric -> per frame, plus "names"
    depth_maps: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # a few frames: (pred, gt)
    view_pairs: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)  # a few: (name, render, real)
    extra: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _clean(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.floating, np.integer)):
        return _clean(x.item())
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _results(rep: MethodReport) -> tuple[dict[str, Any], dict[str, Any]]:
    results: dict[str, Any] = dict(rep.extra)
    per_frame: dict[str, Any] = {}
    p = rep.poses
    if p is not None:
        results.update(
            align=p.align,
            n_frames=p.n_frames,
            n_matched=p.n_matched,
            n_missing_gt=p.n_missing_gt,
            n_unregistered=p.n_unregistered,
            registered_share=p.n_registered / p.n_frames,
            gt_path_length_m=p.gt_path_length,
            ate=p.ate_rmse,
            ate_mean=p.ate_mean,
            ate_median=p.ate_median,
            ate_std=float(np.std(p.ate_per_frame)),
            ate_percent_of_path=p.ate_percent_of_path,
            rpe_trans=p.rpe_trans,
            rpe_trans_x100=p.rpe_trans_x100,
            rpe_rot_deg=p.rpe_rot_deg,
            rpe_trans_per_m=p.rpe_trans_per_m,
            rpe_rot_deg_per_m=p.rpe_rot_deg_per_m,
            sim3_scale=p.sim3_scale,
        )
        per_frame["poses"] = {
            "names": p.names,
            "ate": p.ate_per_frame,
            "missing_gt": p.missing_gt,
            "unregistered": p.unregistered,
        }
    for d in rep.depth:
        for m in d.per_frame:
            results[f"depth_{d.scaling}_{m}"] = d.mean(m)
            results[f"depth_{d.scaling}_{m}_std"] = d.std(m)
        per_frame[f"depth_{d.scaling}"] = {"names": d.names, **d.per_frame, "scale": d.scales}
    if rep.views is not None:
        for m in ("psnr", "ssim", "lpips"):
            values = [v for v in rep.views.get(m, []) if v is not None]
            results[m] = float(np.mean(values)) if values else None
            results[f"{m}_std"] = float(np.std(values)) if values else None
        per_frame["views"] = rep.views
    return results, per_frame


def write_report(out: Path, reports: list[MethodReport], ground_truth: str | None) -> Path:
    """Write ``metrics.json``, ``report.md``, ``report.html``, ``trajectory.png`` and (with views) ``per_frame.png``
    into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    methods = []
    for rep in reports:
        results, per_frame = _results(rep)
        methods.append(
            {
                "method_name": rep.method,
                "inputs": rep.inputs,
                "results": results,
                "per_frame": per_frame,
                "notes": rep.notes,
            }
        )
    doc = {
        "dpsr_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "ground_truth": ground_truth,
        "conventions": CONVENTIONS,
        "methods": methods,
    }
    # Whole files or none: a Makefile reading metrics.json never sees half a report.
    write_text_atomic(out / "metrics.json", json.dumps(_clean(doc), indent=1) + "\n")
    markdown = _markdown(methods, ground_truth)
    write_text_atomic(out / "report.md", markdown)
    poses = [r.poses for r in reports if r.poses is not None]
    psnr = {r.method: r.views["psnr"] for r in reports if r.views is not None}
    if poses:
        write_bytes_atomic(out / "trajectory.png", trajectory_png(poses))
    if psnr:
        write_bytes_atomic(out / "per_frame.png", psnr_png(psnr))
    gallery = Gallery(
        depth={r.method: r.depth_maps for r in reports if r.depth_maps},
        views=[pair for r in reports for pair in r.view_pairs],
    )
    write_html(out / "report.html", markdown, poses, psnr, gallery)
    return out


def _fmt(value: Any, digits: int = 4, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, (int, np.integer)):
        return str(value)
    return f"{value * scale:.{digits}g}"


def _markdown(methods: list[dict], ground_truth: str | None) -> str:
    truth = f"`{ground_truth}`" if ground_truth else "none (held-out views scored against the real frames)"
    lines = ["# dpsr evaluation\n", f"Ground truth: {truth}\n"]
    pose_rows = [m for m in methods if "ate" in m["results"]]
    if pose_rows:
        align = pose_rows[0]["results"]["align"]
        lines += [
            f"## Poses ({align} alignment)\n",
            "ATE: RMSE of camera centres after alignment, in ground-truth units (m) and as % of the ground-truth path. "
            "RPE over consecutive frames: translation x100 (NoPe-NeRF/LocalRF convention), rotation in degrees; "
            "RPE/m: mean over all pairs 1 m apart.\n",
            "| method | frames | registered | matched | unregistered | no GT | ATE (m) | ATE % path | RPE_t x100 | "
            "RPE_r (deg) | RPE_t/m | RPE_r/m (deg) | time (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m in pose_rows:
            r = m["results"]
            lines.append(
                f"| {m['method_name']} | {r['n_frames']} | {100 * r['registered_share']:.0f} % | {r['n_matched']} | "
                f"{r['n_unregistered']} | {r['n_missing_gt']} | "
                f"{_fmt(r['ate'])} | {_fmt(r['ate_percent_of_path'], 3)} | {_fmt(r['rpe_trans_x100'])} | "
                f"{_fmt(r['rpe_rot_deg'])} | "
                f"{_fmt(r['rpe_trans_per_m'])} | {_fmt(r['rpe_rot_deg_per_m'])} | {_fmt(r.get('wall_s'), 3)} |"
            )
        lines.append("")
    depth_keys = sorted(
        {k.split("_")[1] for m in methods for k in m["results"] if k.startswith("depth_") and k.endswith("_abs_rel")}
    )
    for scaling in depth_keys:
        rows = [m for m in methods if f"depth_{scaling}_abs_rel" in m["results"]]
        lines += [
            f"## Depth ({scaling} scaling)\n",
            "| method | Abs Rel | Sq Rel (m) | L1 (cm) | RMSE (cm) |",
            "|---|---|---|---|---|",
        ]
        for m in rows:
            r = m["results"]
            p = f"depth_{scaling}_"
            lines.append(
                f"| {m['method_name']} | {_fmt(r[p + 'abs_rel'])} | {_fmt(r[p + 'sq_rel'])} | "
                f"{_fmt(r[p + 'l1'], scale=100)} | {_fmt(r[p + 'rmse'], scale=100)} |"
            )
        lines.append("")
    view_rows = [m for m in methods if "psnr" in m["results"]]
    if view_rows:
        lines += ["## Views (held-out frames)\n", "| method | PSNR (dB) | SSIM | LPIPS |", "|---|---|---|---|"]
        for m in view_rows:
            r = m["results"]
            lines.append(f"| {m['method_name']} | {_fmt(r['psnr'])} | {_fmt(r['ssim'])} | {_fmt(r['lpips'])} |")
        lines.append("")
    notes = [f"- {m['method_name']}: {n}" for m in methods for n in m["notes"]]
    if notes:
        lines += ["## Notes\n", *notes, ""]
    return "\n".join(lines)
