"""Sparse ORB matches between two frames, and the rotation that best explains matched bearings.

Used where dense methods need a start: the depth stage pre-warps a fast turn by the rotation's homography, and
the tracker starts a wide-baseline pair (an orbit's keyframes, a relocalisation) from matches.
"""

from __future__ import annotations

import cv2
import numpy as np

MIN_MATCHES = 30  # fewer cross-checked matches than this say nothing reliable about a pair


class OrbMatcher:
    """ORB keypoints (pixel coordinates with centres at +0.5) and cross-checked Hamming matches.

    Args:
        features: keypoints detected per image.
    """

    def __init__(self, features: int = 1000) -> None:
        self._orb = cv2.ORB_create(nfeatures=features)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def detect(self, gray: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray | None]:
        """Keypoints ``[M, 2]`` of a uint8 grey image, divided by ``scale`` (an enlarged image's factor), and
        their descriptors (``None`` when there are none)."""
        keypoints, descriptors = self._orb.detectAndCompute(gray, None)
        points = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2)
        return (points + 0.5) / scale, descriptors

    def match(
        self, a: tuple[np.ndarray, np.ndarray | None], b: tuple[np.ndarray, np.ndarray | None]
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Matched points ``(p_a, p_b)`` of two :meth:`detect` results; ``None`` with fewer than
        :data:`MIN_MATCHES` matches."""
        (p_a, d_a), (p_b, d_b) = a, b
        if d_a is None or d_b is None or len(d_a) < MIN_MATCHES or len(d_b) < MIN_MATCHES:
            return None
        matches = self._matcher.match(d_a, d_b)
        if len(matches) < MIN_MATCHES:
            return None
        return p_a[[m.queryIdx for m in matches]], p_b[[m.trainIdx for m in matches]]


def best_rotation(p1: np.ndarray, p2: np.ndarray, K: np.ndarray, rounds: int = 3) -> np.ndarray:
    """The rotation ``R`` that best maps the bearings of pixels ``p1`` onto those of ``p2`` (``b2 ~ R b1``;
    Kabsch, trimmed to the best 80 % each round so that outliers and parallax do not pull it)."""
    Kinv = np.linalg.inv(K)

    def bearings(p: np.ndarray) -> np.ndarray:
        b = np.c_[p, np.ones(len(p))] @ Kinv.T
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    b1, b2 = bearings(p1), bearings(p2)
    keep = np.ones(len(b1), bool)
    for _ in range(rounds):
        u, _, vt = np.linalg.svd(b2[keep].T @ b1[keep])
        R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        err = np.linalg.norm(b2 - b1 @ R.T, axis=1)
        keep = err <= np.quantile(err, 0.8)
    return R


# A closed-form count decides between the essential matrix's candidates when its winner has this many points in
# front and this many times the runner-up's: such a winner is recoverPose's too (docs/depth.md).
DECISIVE_POINTS = 30
DECISIVE_RATIO = 3.0


def pose_from_essential(
    E: np.ndarray, p1: np.ndarray, p2: np.ndarray, K: np.ndarray, inliers: np.ndarray, far: float = 50.0
) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and unit translation (``x2 ~ R x1 + t``) of essential matrix ``E`` that puts the most inlier
    matches (OpenCV pixels ``p1``, ``p2``) in front of both cameras and nearer than ``far`` baselines: OpenCV's
    ``recoverPose``.

    Each point is triangulated in closed form along its first ray, for all four candidates at once, instead of by
    one SVD per point per candidate (which cost more than estimating ``E``). Where that count is not decisive (a
    pair with little parallax, whose points lie near infinity), the answer is ``recoverPose``'s own.
    """
    R1, R2, t = cv2.decomposeEssentialMat(E)
    Kinv = np.linalg.inv(K)
    keep = np.asarray(inliers).reshape(-1).astype(bool)
    x1 = np.c_[p1[keep], np.ones(keep.sum())] @ Kinv.T
    x2 = np.c_[p2[keep], np.ones(keep.sum())] @ Kinv.T
    candidates = ((R1, t[:, 0]), (R2, t[:, 0]), (R1, -t[:, 0]), (R2, -t[:, 0]))
    counts = []
    for R, t_k in candidates:
        # z1 R x1 + t ~ x2: least squares on (z1 R x1 + t) x x2 = 0.
        a = np.cross(x1 @ R.T, x2)
        b = np.cross(np.broadcast_to(t_k, x2.shape), x2)
        z1 = -(a * b).sum(-1) / np.maximum((a * a).sum(-1), 1e-300)
        z2 = z1 * (x1 @ R[2]) + t_k[2]
        counts.append(int(((z1 > 0) & (z1 < far) & (z2 > 0) & (z2 < far)).sum()))
    best, second = sorted(counts, reverse=True)[:2]
    if best >= DECISIVE_POINTS and best >= DECISIVE_RATIO * second:
        return candidates[int(np.argmax(counts))]
    _, R, t, _ = cv2.recoverPose(E, p1, p2, K, mask=np.asarray(inliers).copy())
    return R, t[:, 0]


def homography_inliers(p1: np.ndarray, p2: np.ndarray, threshold_px: float = 3.0) -> np.ndarray | None:
    """Which matches a RANSAC homography keeps (a rotation, or a plane, explains them); ``None`` when fewer
    than 20 do."""
    _, inliers = cv2.findHomography(p1, p2, cv2.RANSAC, threshold_px)
    if inliers is None or inliers.sum() < 20:
        return None
    return inliers[:, 0].astype(bool)
