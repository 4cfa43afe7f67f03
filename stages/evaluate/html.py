"""``report.html``: the evaluation as one self-contained page (tables, and every plot inlined as a PNG).

It shows the tables of ``report.md``; the trajectories from above and each method's error per axis over time;
the ATE and PSNR per frame; depth colour maps (ground truth beside each depth method) for a few frames; and the
held-out renders beside the real frames. Nothing is linked: the file opens on its own, anywhere.
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.atomic import write_text_atomic
from .poses import PoseEvaluation

GALLERY_FRAMES = 4  # frames shown in the depth and render galleries

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f2f2f2; }
figure { margin: 1em 0 2em; }
img { max-width: 100%; }
figcaption { color: #555; font-size: 0.9em; }
"""


@dataclass
class Gallery:
    """Images the page shows beside the numbers.

    Attributes:
        depth: per depth method, ``{frame name: (predicted depth, ground-truth depth)}``, metres (the prediction
            median-scaled to the ground truth).
        views: ``(name, render, real frame)`` of a few held-out frames, RGB in [0, 1].
    """

    depth: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]
    views: list[tuple[str, np.ndarray, np.ndarray]]


def pick(names: list[str], count: int = GALLERY_FRAMES) -> list[str]:
    """``count`` names spread evenly over ``names``."""
    if len(names) <= count:
        return list(names)
    return [names[int(i)] for i in np.linspace(0, len(names) - 1, count).round()]


def write_html(path: Path, markdown: str, poses: list[PoseEvaluation], per_frame_psnr: dict, gallery: Gallery) -> None:
    """Write the page: ``markdown`` (the tables of ``report.md``) as HTML, then the figures."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>dpsr evaluation</title><style>{STYLE}</style>"]
    parts.append("</head><body>")
    parts.append(_markdown_html(markdown))
    figures = []
    if poses:
        figures.append((trajectory_png(poses), "Camera centres from above (ground truth's two main directions)."))
        figures.append(
            (_errors_over_time(poses), "Error of each camera centre per axis, and its norm (linear, then log scale).")
        )
    if per_frame_psnr:
        figures.append((psnr_png(per_frame_psnr), "PSNR of each held-out frame."))
    if gallery.depth:
        figures.append((_depth_maps(gallery.depth), "Depth (inverse, turbo), same colour range per frame."))
    if gallery.views:
        figures.append((_renders(gallery.views), "Held-out renders (left) beside the real frames (right)."))
    parts.append("<h2>Figures</h2>")
    for png, caption in figures:
        encoded = base64.b64encode(png).decode()
        parts.append(f"<figure><img src='data:image/png;base64,{encoded}'><figcaption>{caption}</figcaption></figure>")
    parts.append("</body></html>\n")
    write_text_atomic(path, "\n".join(parts))


def _markdown_html(markdown: str) -> str:
    """The subset of Markdown ``report.md`` uses: headings, paragraphs, bullet lists and tables."""
    out: list[str] = []
    table: list[list[str]] = []

    def flush() -> None:
        if table:
            head, *body = table
            out.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr>")
            out.extend("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in body)
            out.append("</table>")
            table.clear()

    for line in markdown.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= {"-", ":"} for c in cells):
                table.append(cells)
            continue
        flush()
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{_inline(line.lstrip('#').strip())}</h{level}>")
        elif line.startswith("- "):
            out.append(f"<ul><li>{_inline(line[2:])}</li></ul>")
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
    flush()
    return "\n".join(out)


def _inline(text: str) -> str:
    """Escape, then render ``code`` spans."""
    pieces = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if k % 2 else p for k, p in enumerate(pieces))


def _figure(rows: int, cols: int, size: tuple[float, float]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    return plt, fig, axes


def _png(plt, fig) -> bytes:
    buffer = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    return buffer.getvalue()


def trajectory_png(poses: list[PoseEvaluation]) -> bytes:
    """Camera centres from above: the ground truth's two directions of largest spread."""
    gt = poses[0].gt_xyz
    centre = gt.mean(0)
    axes2 = np.linalg.svd(gt - centre, full_matrices=False)[2][:2].T
    plt, fig, ax = _figure(1, 1, (7, 6))
    ax = ax[0, 0]
    g2 = (gt - centre) @ axes2
    ax.plot(g2[:, 0], g2[:, 1], "k-", lw=2, label="ground truth")
    for p in poses:
        e2 = (p.aligned_xyz - centre) @ axes2
        ax.plot(e2[:, 0], e2[:, 1], "-", lw=1.2, label=f"{p.method} (ATE {p.ate_rmse:.3g})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"trajectories after {poses[0].align} alignment (top-down)")
    ax.legend(loc="best", fontsize=8)
    return _png(plt, fig)


def _errors_over_time(poses: list[PoseEvaluation]) -> bytes:
    plt, fig, axes = _figure(4, 1, (9, 8))
    errors = [p.aligned_xyz - p.gt_xyz for p in poses]
    # Linear up to the best method's typical error, logarithmic beyond: a failed baseline does not flatten the rest.
    typical = [float(np.percentile(np.linalg.norm(e, axis=1), 95)) for e in errors if len(e)]
    linear = max(min(typical, default=1.0), 1e-9)
    for p, error in zip(poses, errors):
        for k, label in enumerate("xyz"):
            axes[k, 0].plot(error[:, k], lw=1, label=p.method)
            axes[k, 0].set_ylabel(f"{label} error")
        axes[3, 0].plot(np.linalg.norm(error, axis=1), lw=1, label=p.method)
    for ax in axes[:, 0]:
        ax.set_yscale("symlog", linthresh=linear)
    axes[3, 0].set_ylabel("|error|")
    axes[3, 0].set_xlabel("matched frame")
    axes[0, 0].legend(loc="best", fontsize=8)
    return _png(plt, fig)


def psnr_png(per_frame: dict[str, list[float]]) -> bytes:
    """PSNR per held-out frame, a line per method."""
    plt, fig, ax = _figure(1, 1, (9, 3.5))
    for method, values in per_frame.items():
        ax[0, 0].plot(values, ".-", label=method)
    ax[0, 0].set_xlabel("held-out frame")
    ax[0, 0].set_ylabel("PSNR (dB)")
    ax[0, 0].legend(loc="best", fontsize=8)
    return _png(plt, fig)


def _depth_maps(depth: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]) -> bytes:
    methods = list(depth)
    names = pick(sorted({n for maps in depth.values() for n in maps}))
    plt, fig, axes = _figure(len(names), 1 + len(methods), (2.6 * (1 + len(methods)), 2.2 * len(names)))
    for row, name in enumerate(names):
        gt = next(maps[name][1] for maps in depth.values() if name in maps)
        inv_gt = np.where(gt > 0, 1.0 / np.maximum(gt, 1e-9), np.nan)
        lo, hi = np.nanpercentile(inv_gt, [2, 98]) if np.isfinite(inv_gt).any() else (0.0, 1.0)
        panels = [("ground truth", inv_gt)]
        for method in methods:
            pred = depth[method].get(name, (None, None))[0]
            inv = None if pred is None else np.where(pred > 0, 1.0 / np.maximum(pred, 1e-9), np.nan)
            panels.append((method, inv))
        for col, (title, image) in enumerate(panels):
            ax = axes[row, col]
            ax.axis("off")
            if image is not None:
                ax.imshow(image, cmap="turbo", vmin=lo, vmax=hi)
            ax.set_title(f"{title}\n{name}" if col == 0 else title, fontsize=7)
    return _png(plt, fig)


def _renders(views: list[tuple[str, np.ndarray, np.ndarray]]) -> bytes:
    plt, fig, axes = _figure(len(views), 2, (6, 2.4 * len(views)))
    for row, (name, render, real) in enumerate(views):
        for col, (title, image) in enumerate((("render", render), ("real", real))):
            axes[row, col].imshow(np.clip(image, 0, 1))
            axes[row, col].axis("off")
            axes[row, col].set_title(f"{title}: {name}", fontsize=7)
    return _png(plt, fig)
