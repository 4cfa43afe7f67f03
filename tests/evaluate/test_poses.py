import numpy as np
import pytest

from stages.common.errors import DpsrInputError
from stages.common.geometry import se3_exp
from stages.evaluate.poses import evaluate_poses


def walk(n=40):
    """A 2-D walk with turns: c2w poses along a curve, looking along it."""
    s = np.linspace(0, 8, n)
    xy = np.stack([s, np.sin(s / 2) * 2], -1)
    poses = []
    for (x, y), yaw in zip(xy, np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))):
        T = se3_exp(np.array([0, 0, 0, 0, 0, yaw]))
        T[:3, 3] = [x, y, 1.5]
        poses.append(T)
    return np.stack(poses)


def similarity(scale=2.5):
    S = se3_exp(np.array([3.0, -1.0, 0.5, 0.3, -0.2, 1.1]))
    return S, scale


def evaluate(est, gt, align="sim3", registered=None):
    n = len(gt)
    names = [f"{k:04d}.png" for k in range(n)]
    reg = np.ones(n, bool) if registered is None else registered
    return evaluate_poses("m", names, est, reg, np.arange(n), gt, align=align)


def apply_similarity(poses, S, scale):
    out = poses.copy()
    out[:, :3, :3] = S[:3, :3] @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


def test_similarity_transformed_trajectory_is_perfect_only_with_sim3():
    gt = walk()
    S, scale = similarity()
    est = apply_similarity(gt, S, scale)
    sim3 = evaluate(est, gt, "sim3")
    assert sim3.ate_rmse < 1e-9 and sim3.rpe_trans < 1e-9 and sim3.rpe_rot_deg < 1e-6
    assert sim3.sim3_scale == pytest.approx(1 / scale)
    se3 = evaluate(est, gt, "se3")
    assert se3.ate_rmse > 0.5
    none = evaluate(est, gt, "none")
    assert none.ate_rmse > se3.ate_rmse


def test_known_perturbation_gives_known_error():
    gt = walk()
    # Alternate +d / -d along a fixed axis: the centroid is unchanged, so alignment cannot absorb it.
    d = 0.05
    est = gt.copy()
    signs = np.where(np.arange(len(gt)) % 2 == 0, 1.0, -1.0)
    est[:, 2, 3] += d * signs
    result = evaluate(est, gt, "se3")
    assert result.ate_rmse == pytest.approx(d, rel=1e-3)
    # Consecutive frames differ by 2d in z, plus nothing in rotation.
    assert result.rpe_trans == pytest.approx(2 * d, rel=1e-3)
    assert result.rpe_rot_deg < 1e-6
    # A constant yaw error of 1 degree on every frame gives no RPE rotation; one on every other frame gives 1 degree.
    R = se3_exp(np.array([0, 0, 0, 0, 0, np.deg2rad(1.0)]))
    est2 = gt.copy()
    est2[::2] = est2[::2] @ R
    assert evaluate(est2, gt, "none").rpe_rot_deg == pytest.approx(1.0, rel=1e-6)


def test_path_percentage_and_unregistered_frames_are_reported():
    gt = walk()
    est = gt.copy()
    est[:, 0, 3] += np.linspace(0, 0.1, len(gt))
    reg = np.ones(len(gt), bool)
    reg[5] = reg[17] = False
    result = evaluate(est, gt, "sim3", registered=reg)
    assert result.n_matched == len(gt) - 2 and result.n_unregistered == 2
    assert result.unregistered == ["0005.png", "0017.png"]
    assert result.ate_percent_of_path == pytest.approx(100 * result.ate_rmse / result.gt_path_length)
    assert result.gt_path_length > 8
    assert result.rpe_trans_per_m is not None


def test_too_few_frames_is_an_input_error():
    gt = walk(5)
    with pytest.raises(DpsrInputError, match="need at least 3"):
        evaluate(gt, gt, registered=np.array([True, True, False, False, False]))
