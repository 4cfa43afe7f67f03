"""Two-view geometry helpers against OpenCV: the essential matrix's pose and the closed-form cheirality count."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.common.geometry import so3_exp
from stages.common.matching import pose_from_essential

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def _pair(baseline: float, seed: int, depth_range=(2.0, 8.0)):
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-2, 2, (600, 2)), rng.uniform(*depth_range, 600)]
    R = so3_exp(np.radians([2.0, -3.0, 1.0]))
    t = baseline * np.array([0.8, 0.1, 0.3])

    def pixels(P):
        uv = P @ K.T
        return uv[:, :2] / uv[:, 2:]

    p1 = pixels(points) + rng.normal(0, 0.2, (600, 2))
    p2 = pixels(points @ R.T + t) + rng.normal(0, 0.2, (600, 2))
    return p1, p2, R, t


def _recover_pose_calls(monkeypatch) -> list:
    calls: list = []
    original = cv2.recoverPose

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(cv2, "recoverPose", counted)
    return calls


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_pose_is_recover_poses_and_the_true_one(seed, monkeypatch):
    p1, p2, R_true, t_true = _pair(0.3, seed)
    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.USAC_ACCURATE, prob=0.999, threshold=0.5)
    calls = _recover_pose_calls(monkeypatch)
    R, t = pose_from_essential(E, p1, p2, K, mask)
    assert not calls  # decided by the closed-form count
    _, R_cv, t_cv, _ = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
    np.testing.assert_array_equal(R, R_cv)
    np.testing.assert_array_equal(t, t_cv[:, 0])
    assert np.degrees(np.arccos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1))) < 0.5
    assert t @ t_true / np.linalg.norm(t_true) > 0.99


def test_without_parallax_it_is_recover_poses_choice(monkeypatch):
    # Points thousands of baselines away: no candidate puts them within 50 baselines, the count decides nothing.
    p1, p2, _, _ = _pair(0.001, 3, depth_range=(50.0, 80.0))
    E, mask = cv2.findEssentialMat(p1, p2, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    E = E[:3]
    calls = _recover_pose_calls(monkeypatch)
    R, t = pose_from_essential(E, p1, p2, K, mask)
    assert calls == [1]
    _, R_cv, t_cv, _ = cv2.recoverPose(E, p1, p2, K, mask=mask.copy())
    np.testing.assert_array_equal(R, R_cv)
    np.testing.assert_array_equal(t, t_cv[:, 0])
