"""ATE and RPE through evo's own API, with Sim(3), SE(3) or no alignment.

Conventions (stated in every report):

* ATE is the RMSE of camera-centre errors after aligning the estimate to the ground truth (Umeyama via evo),
  in ground-truth units (metres), and also as a percentage of the ground-truth path length.
* RPE is over consecutive matched frames, the mean over pairs: translation in ground-truth units and x100
  (the NoPe-NeRF / LocalRF convention), rotation in degrees. RPE over a fixed distance (default every 1 m)
  is added for trajectories long enough to have such pairs.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from evo import main_ape, main_rpe
from evo.core.geometry import GeometryException
from evo.core.lie_algebra import LieAlgebraException
from evo.core.metrics import PoseRelation, Unit
from evo.core.trajectory import PosePath3D

from ..common.errors import DpsrInputError

ALIGNMENTS = ("sim3", "se3", "none")


@dataclass
class PoseEvaluation:
    """Pose metrics of one method against ground truth."""

    method: str
    align: str
    n_frames: int
    n_matched: int
    n_registered: int
    n_missing_gt: int
    n_unregistered: int
    gt_path_length: float
    ate_rmse: float
    ate_mean: float
    ate_median: float
    ate_percent_of_path: float
    rpe_trans: float
    rpe_rot_deg: float
    rpe_trans_per_m: float | None
    rpe_rot_deg_per_m: float | None
    sim3_scale: float
    names: list[str] = field(default_factory=list)
    ate_per_frame: list[float] = field(default_factory=list)
    aligned_xyz: np.ndarray | None = None
    gt_xyz: np.ndarray | None = None
    missing_gt: list[str] = field(default_factory=list)
    unregistered: list[str] = field(default_factory=list)

    @property
    def rpe_trans_x100(self) -> float:
        return 100.0 * self.rpe_trans


def _path(poses: np.ndarray) -> PosePath3D:
    return PosePath3D(poses_se3=[np.array(p, dtype=np.float64) for p in poses])


def evaluate_poses(
    method: str,
    names: list[str],
    est_c2w: np.ndarray,
    registered: np.ndarray,
    gt_index: np.ndarray,
    gt_c2w: np.ndarray,
    align: str = "sim3",
    rpe_delta_m: float = 1.0,
) -> PoseEvaluation:
    """Evaluate estimated c2w poses against ground truth.

    Args:
        method: a name for the report.
        names: frame names of the estimate, in sequence order.
        est_c2w: ``[N, 4, 4]`` estimated poses.
        registered: ``[N]`` whether each frame has an estimate at all.
        gt_index: ``[N]`` index into ``gt_c2w`` of each frame, -1 where ground truth has none.
        gt_c2w: ground-truth poses.
        align: ``sim3`` (default, for monocular methods), ``se3`` or ``none``.
        rpe_delta_m: distance of the fixed-distance RPE.
    """
    if align not in ALIGNMENTS:
        raise DpsrInputError(f"--align must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    registered = np.asarray(registered, bool)
    has_gt = gt_index >= 0
    use = registered & has_gt
    if use.sum() < 3:
        raise DpsrInputError(
            f"{method}: only {int(use.sum())} of {len(names)} frames are both registered and in the ground truth; "
            "need at least 3 to align and evaluate"
        )
    ref = _path(gt_c2w[gt_index[use]])
    est = _path(est_c2w[use])
    do_align, scale = align != "none", align == "sim3"
    try:
        return _evaluate(
            method,
            names,
            est_c2w,
            registered,
            gt_index,
            gt_c2w,
            align,
            rpe_delta_m,
            use,
            has_gt,
            ref,
            est,
            do_align,
            scale,
        )
    except GeometryException as exc:
        raise DpsrInputError(
            f"{method}: cannot align the trajectory to the ground truth ({exc}); are all its poses alike?"
        ) from None
    except LieAlgebraException as exc:
        raise DpsrInputError(f"{method}: a pose is not a rigid transform ({exc})") from None


def _evaluate(
    method, names, est_c2w, registered, gt_index, gt_c2w, align, rpe_delta_m, use, has_gt, ref, est, do_align, scale
) -> PoseEvaluation:
    # evo aligns in place, so every call gets its own copies.
    ape = main_ape.ape(
        copy.deepcopy(ref), copy.deepcopy(est), PoseRelation.translation_part, align=do_align, correct_scale=scale
    )
    kwargs = dict(align=do_align, correct_scale=scale)
    rpe_t = main_rpe.rpe(
        copy.deepcopy(ref), copy.deepcopy(est), PoseRelation.translation_part, delta=1, delta_unit=Unit.frames, **kwargs
    )
    rpe_r = main_rpe.rpe(
        copy.deepcopy(ref),
        copy.deepcopy(est),
        PoseRelation.rotation_angle_deg,
        delta=1,
        delta_unit=Unit.frames,
        **kwargs,
    )
    gt_xyz = ref.positions_xyz
    path_length = float(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1).sum())
    per_m_t = per_m_r = None
    if path_length > 2 * rpe_delta_m:
        try:
            per_m_t = _rpe_distance(ref, est, PoseRelation.translation_part, rpe_delta_m, kwargs)
            per_m_r = _rpe_distance(ref, est, PoseRelation.rotation_angle_deg, rpe_delta_m, kwargs)
        except Exception:  # evo raises when no pair is within its distance tolerance
            per_m_t = per_m_r = None
    sim3 = ape.np_arrays.get("alignment_transformation_sim3")
    sim3_scale = float(np.cbrt(np.linalg.det(sim3[:3, :3]))) if sim3 is not None else 1.0
    used_names = [n for n, u in zip(names, use) if u]
    return PoseEvaluation(
        method=method,
        align=align,
        n_frames=len(names),
        n_matched=int(use.sum()),
        n_registered=int(registered.sum()),
        n_missing_gt=int((~has_gt).sum()),
        n_unregistered=int((has_gt & ~registered).sum()),
        gt_path_length=path_length,
        ate_rmse=float(ape.stats["rmse"]),
        ate_mean=float(ape.stats["mean"]),
        ate_median=float(ape.stats["median"]),
        ate_percent_of_path=100.0 * float(ape.stats["rmse"]) / path_length if path_length > 0 else float("nan"),
        rpe_trans=float(rpe_t.stats["mean"]),
        rpe_rot_deg=float(rpe_r.stats["mean"]),
        rpe_trans_per_m=per_m_t,
        rpe_rot_deg_per_m=per_m_r,
        sim3_scale=sim3_scale,
        names=used_names,
        ate_per_frame=[float(e) for e in ape.np_arrays["error_array"]],
        aligned_xyz=ape.trajectories["estimate"].positions_xyz,
        gt_xyz=gt_xyz,
        missing_gt=[n for n, h in zip(names, has_gt) if not h],
        unregistered=[n for n, h, r in zip(names, has_gt, registered) if h and not r],
    )


def _rpe_distance(ref: PosePath3D, est: PosePath3D, relation: PoseRelation, delta: float, kwargs: dict) -> float:
    result = main_rpe.rpe(
        copy.deepcopy(ref), copy.deepcopy(est), relation, delta=delta, delta_unit=Unit.meters, all_pairs=True, **kwargs
    )
    return float(result.stats["mean"])
