"""How good two-view depth from optical flow can be on a sequence, by the pose each pair is triangulated with.

For pairs of frames (every ``--every``-th frame against the frames ``--offsets`` later), DIS flow as the geometric
prior runs it, pre-warped by the homography of the track's rotation, on its forward-backward-consistent pixels of
above-median gradient, and four poses for the pair: the essential matrix (the prior's own, USAC_ACCURATE at
0.5 px), the track's rotation with the translation direction fitted linearly to the flow (the epipole,
reweighted least squares), the ground-truth rotation with that linear translation, and the ground-truth pose.
Each pose triangulates the same pixels (reprojection under 1.5 px kept), scored against the ground-truth depth
(median scaling). Prints the translation-direction and rotation errors of the pair poses and the depth Abs Rel,
per pair and summarised.
Ground truth only scores; nothing here feeds a stage.
Run: `.venv/bin/python benchmarks/two_view_depth.py FRAMES --track track.h5 [--every 20] [--offsets 8,12,18]`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from stages.common.datasets import load_ground_truth
from stages.common.flow import DenseFlow, forward_backward_error, normalised_rays, triangulate_along_rays
from stages.common.frames import FrameOptions
from stages.common.geometry import invert_pose, pixel_centres, so3_log
from stages.common.matching import pose_from_essential
from stages.evaluate.depth import depth_errors
from stages.evaluate.readers import read_poses


def relative(c2w: np.ndarray, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` mapping camera ``i`` points into camera ``j``."""
    T = invert_pose(c2w[j]) @ c2w[i]
    return T[:3, :3], T[:3, 3]


def linear_translation(R: np.ndarray, rays_i: np.ndarray, rays_j: np.ndarray) -> np.ndarray:
    """Unit translation of a pair whose rotation is ``R``: each match asks ``t . ((R r_i) x r_j) = 0``, solved by
    reweighted least squares; the sign puts most points in front of camera ``i``."""
    normals = np.cross(rays_i @ R.T, rays_j)
    weights = np.ones(len(normals))
    for _ in range(5):
        t = np.linalg.svd(normals * weights[:, None], full_matrices=False)[2][-1]
        residual = np.abs(normals @ t) / np.maximum(np.linalg.norm(normals, axis=1), 1e-12)
        weights = 1.0 / np.maximum(residual, np.median(residual))
    b = np.cross(np.broadcast_to(t, rays_j.shape), rays_j)
    z = -(normals * b).sum(-1) / np.maximum((normals * normals).sum(-1), 1e-12)
    return t if (z > 0).mean() > 0.5 else -t


def angle(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between two directions, sign ignored."""
    cos = abs(a @ b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rotation_angle(A: np.ndarray, B: np.ndarray) -> float:
    """Degrees of the rotation between ``A`` and ``B``."""
    return float(np.degrees(np.linalg.norm(so3_log(A.T @ B))))


def abs_rel(depth: np.ndarray, truth: np.ndarray) -> float:
    """Abs Rel after median scaling, on the pixels both have; ``depth`` is at working size, ``truth`` full size."""
    depth = cv2.resize(depth.astype(np.float32), (truth.shape[1], truth.shape[0]), interpolation=cv2.INTER_NEAREST)
    valid = (truth > 0) & (depth > 0) & np.isfinite(depth)
    if valid.sum() < 100:
        return float("nan")
    scale = np.median(truth[valid]) / np.median(depth[valid])
    return depth_errors(depth[valid] * scale, truth[valid])["abs_rel"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("frames", type=Path, help="a TUM RGB-D folder or dpsr scene (poses and depth)")
    parser.add_argument("--track", type=Path, required=True, help="a track artifact of those frames")
    parser.add_argument("--every", type=int, default=20)
    parser.add_argument("--first", type=int, default=10)
    parser.add_argument("--offsets", default="8,12,18")
    args = parser.parse_args()

    frames = FrameOptions().load(args.frames)
    K, W, H = frames.intrinsics, frames.width, frames.height
    Kcv = K.matrix()
    Kcv[:2, 2] -= 0.5  # OpenCV: pixel centres at integers
    truth = load_ground_truth(args.frames)
    track = read_poses(args.track)
    index = truth.match(track.names)
    gt_c2w, track_c2w = truth.c2w[index], track.c2w
    flow = DenseFlow(W, H)
    uv = pixel_centres(W, H).astype(np.float32)
    rays = normalised_rays(uv, K).reshape(-1, 3)
    offsets = [int(x) for x in args.offsets.split(",")]

    print(
        "| pair | parallax (px) | t-dir error: E / track R / GT R (deg) | rotation error: E / track (deg) | "
        "Abs Rel: E / track R + linear t / GT R + linear t / GT pose |"
    )
    print("|---|---|---|---|---|")
    rows = []
    for i in range(args.first, len(frames), args.every):
        for j in (i + k for k in offsets if i + k < len(frames)):
            if index[i] < 0 or index[j] < 0 or (depth_i := truth.depth_m(int(index[i]))) is None:
                continue
            R_track, _ = relative(track_c2w, i, j)
            homography = K.matrix() @ R_track @ np.linalg.inv(K.matrix())
            rgb_i = frames.read(i)
            a, b = flow.prepare(rgb_i), flow.prepare(frames.read(j))
            fwd, bwd = flow.warped(a, b, homography), flow.warped(b, a, np.linalg.inv(homography))
            fb_error, inside = forward_backward_error(uv, fwd, bwd)
            gray = cv2.cvtColor(rgb_i, cv2.COLOR_RGB2GRAY).astype(np.float32)
            gradient = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
            keep = ((fb_error < 0.5) & inside & (gradient > np.median(gradient))).reshape(-1)
            p1 = uv.reshape(-1, 2)[keep]
            p2 = p1 + fwd.reshape(-1, 2)[keep]
            E, mask = cv2.findEssentialMat(p1 - 0.5, p2 - 0.5, Kcv, cv2.USAC_ACCURATE, 0.999, 0.5)
            if E is None or E.shape != (3, 3):
                continue
            R_e, t_e = pose_from_essential(E, p1 - 0.5, p2 - 0.5, Kcv, mask)
            R_gt, t_gt = relative(gt_c2w, i, j)
            rays_j = normalised_rays(p2, K)
            derotated = np.c_[p1, np.ones(len(p1))] @ homography.T
            parallax = float(np.median(np.linalg.norm(p2 - derotated[:, :2] / derotated[:, 2:], axis=1)))
            t_track = linear_translation(R_track, rays[keep], rays_j)
            t_gt_rot = linear_translation(R_gt, rays[keep], rays_j)
            scores = []
            for R, t in ((R_e, t_e), (R_track, t_track), (R_gt, t_gt_rot), (R_gt, t_gt / np.linalg.norm(t_gt))):
                z, reprojection = triangulate_along_rays(rays[keep], p2, K, R, t)
                depth = np.zeros(W * H, np.float32)
                depth[keep] = np.where((reprojection < 1.5) & (z > 0), z, 0.0)
                scores.append(abs_rel(depth.reshape(H, W), depth_i))
            row = [
                parallax,
                angle(t_e, t_gt),
                angle(t_track, t_gt),
                angle(t_gt_rot, t_gt),
                rotation_angle(R_e, R_gt),
                rotation_angle(R_track, R_gt),
                *scores,
            ]
            rows.append(row)
            print(
                f"| {i}-{j} | {row[0]:.1f} | {row[1]:.1f} / {row[2]:.1f} / {row[3]:.1f} | "
                f"{row[4]:.2f} / {row[5]:.2f} | " + " / ".join(f"{s:.3f}" for s in scores) + " |"
            )
    if not rows:
        raise SystemExit(f"{args.frames}: no pair with ground-truth depth and poses")
    table = np.array(rows)
    for label, value in (("median", np.nanmedian(table, 0)), ("mean", np.nanmean(table, 0))):
        print(
            f"| {label} ({len(table)} pairs) | {value[0]:.1f} | {value[1]:.1f} / {value[2]:.1f} / {value[3]:.1f} | "
            f"{value[4]:.2f} / {value[5]:.2f} | " + " / ".join(f"{s:.3f}" for s in value[6:]) + " |"
        )


if __name__ == "__main__":
    main()
