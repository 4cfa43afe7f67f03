"""Depth errors against ground truth: Abs Rel, Sq Rel, L1 and RMSE, in metres.

A monocular prior has no metric scale, so predictions are scaled before scoring:

* ``median``: per frame, by median(gt) / median(pred) over valid pixels (the customary, lenient score);
* ``sequence``: one scale for the whole sequence, the median of gt / pred over every valid pixel
  (the honest score for a reconstruction that claims to be consistent);
* ``none``: as given, for metric predictions.

Only pixels with valid ground truth (finite, > 0, and below ``max_depth`` when set) and a positive
prediction are scored.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..common.errors import DpsrInputError

SCALINGS = ("median", "sequence", "none")
METRICS = ("abs_rel", "sq_rel", "l1", "rmse")


@dataclass
class DepthEvaluation:
    """Per-frame and mean depth errors for one scaling."""

    method: str
    scaling: str
    names: list[str]
    per_frame: dict[str, list[float]]
    scales: list[float]
    valid_fraction: list[float] = field(default_factory=list)

    def mean(self, metric: str) -> float:
        return float(np.mean(self.per_frame[metric]))

    def std(self, metric: str) -> float:
        return float(np.std(self.per_frame[metric]))


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Errors between matched valid depths (1-D arrays of metres)."""
    diff = pred - gt
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "l1": float(np.mean(np.abs(diff))),
        "rmse": float(np.sqrt(np.mean(diff**2))),
    }


def inverse_to_depth(inv_depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize an inverse-depth map to ``(H, W)`` (bilinear, in inverse depth) and invert; 0 where invalid."""
    inv = np.asarray(inv_depth, dtype=np.float32)
    if inv.shape != shape:
        inv = cv2.resize(inv, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    with np.errstate(divide="ignore"):
        return np.where(inv > 1e-8, 1.0 / np.maximum(inv, 1e-8), 0.0).astype(np.float32)


def evaluate_depth(
    method: str,
    names: list[str],
    pred_depth: list[np.ndarray],
    gt_depth: list[np.ndarray],
    scaling: str = "median",
    max_depth: float | None = None,
) -> DepthEvaluation:
    """Score predicted depth maps (metres up to scale, same size as ground truth) against ground truth."""
    if scaling not in SCALINGS:
        raise DpsrInputError(f"depth scaling must be one of {', '.join(SCALINGS)}, got {scaling!r}")
    pairs, fractions = [], []
    for name, pred, gt in zip(names, pred_depth, gt_depth):
        if pred.shape != gt.shape:
            raise ValueError(f"{name}: prediction {pred.shape} and ground truth {gt.shape} differ in size")
        valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
        if max_depth is not None:
            valid &= gt < max_depth
        fractions.append(float(valid.mean()))
        pairs.append((pred[valid].astype(np.float64), gt[valid].astype(np.float64)))
    if not any(len(g) for _, g in pairs):
        raise DpsrInputError(f"{method}: no pixel has both valid ground-truth depth and a prediction")
    if scaling == "sequence":
        ratios = np.concatenate([g / p for p, g in pairs if len(g)])
        scales = [float(np.median(ratios))] * len(pairs)
    elif scaling == "median":
        scales = [float(np.median(g) / np.median(p)) if len(g) else float("nan") for p, g in pairs]
    else:
        scales = [1.0] * len(pairs)
    per_frame: dict[str, list[float]] = {m: [] for m in METRICS}
    kept = []
    for name, (p, g), s in zip(names, pairs, scales):
        if not len(g):
            continue
        errors = depth_errors(p * s, g)
        for m in METRICS:
            per_frame[m].append(errors[m])
        kept.append(name)
    return DepthEvaluation(
        method, scaling, kept, per_frame, [s for s, (_, g) in zip(scales, pairs) if len(g)], fractions
    )
