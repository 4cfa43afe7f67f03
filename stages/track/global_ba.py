"""Global bundle adjustment of a finished track over long point tracks.

The FBA tracker ties each frame's depth prior to the last few frames' map, so its scale walks slowly over a
long sequence: every scale fit and window passes its error on. A point that stays in view for tens of frames
ties all of them to one scale. This pass follows corners through the whole sequence (pyramidal Lucas-Kanade,
forward-backward checked), triangulates each track with the tracker's poses (a track with too little parallax
starts as a far point at the median depth), and refines every pose and point together: Levenberg-Marquardt on
the Cauchy-robust reprojection error, with the points eliminated by a Schur complement and the reduced camera
system solved as a sparse matrix (SuperLU). Every third frame is adjusted (every frame in fast turns), the first
two of them held (the gauge: origin, orientation and scale); the frames between, and those with too few
observations, move by a blend of the corrections of the adjusted frames on either side, and are then posed on
the adjusted points they see, where they see enough of them. Across a step that too few point tracks span (a fast
turn the corners did not survive) the tracker's relative pose is held. Points come from the frames and the
tracker's poses alone.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from ..common import progress
from ..common.camera import backproject, project, projection_jacobian, twist_jacobian
from ..common.frames import FrameSet
from ..common.geometry import Intrinsics, blend_poses, hat, invert_pose, orthonormalize, se3_exp, se3_log, so3_log
from .config import GlobalBAConfig

log = logging.getLogger("dpsr")

CORNER_SPACING_PX = 6  # minimum distance between tracked corners
# Lucas-Kanade window: walking forward magnifies a patch, and large windows make the tracks lag the true image
# motion, which shrinks the adjusted trajectory (measured: docs/track.md).
LK_WINDOW = (9, 9)
LK_ITERATIONS = 30
LK_EPSILON_PX = 0.01
GAUGE_FRAMES = 2  # the first adjusted frames are held: they set the origin, the orientation and the scale
POINT_STEPS = 3  # points-only Gauss-Newton steps after each accepted joint step
EXPLODED_PX = 100.0  # a residual this large after a step means the point crossed or neared a camera
MIN_DAMPING = 1e-10  # the scale walk is a direction of very low curvature: a higher floor damps its steps away
COVARIANCE_CHUNK = 64  # cameras whose covariance columns are solved for at once
MEDIAN_NORM_PER_SIGMA = 1.1774  # a 2-D Gaussian residual's median length over its per-axis sigma: sqrt(2 ln 2)
MIN_SIGMA_PX = 0.1  # corner tracks are not more exact than this, however well they fit
UNDETERMINED_STEP = 1.0  # a step whose standard deviation exceeds this share of its length is undetermined
RESECT_ITERATIONS = 10  # Levenberg-Marquardt iterations posing a frame between adjusted ones on the points
PAIR_CHUNK = 16384  # observation pairs whose camera couplings are formed at once
MIN_POINTS = 20  # triangulated points the adjustment needs: they set the scene's depth for the far points too
# A weak link's relative pose is held to the tracker's this closely (standard deviations, each costing as much as one
# observation off by the Cauchy scale): about the tracker's own error on a pair.
LINK_SIGMA_DEG = 0.1
LINK_SIGMA_STEP = 0.1  # share of the step's length (at least the median step's)


@dataclass
class PointTracks:
    """Observations of tracked points, sorted by point.

    Attributes:
        point: ``[n]`` point index of each observation (0 .. n_points - 1).
        frame: ``[n]`` frame index of each observation.
        uv: ``[n, 2]`` pixel coordinates (pixel centres at +0.5).
        n_points: number of points.
        ids: ``[n_points]`` each point's index in the tracks it was taken from by :meth:`subset` (ascending);
            ``None``: its own index.
    """

    point: np.ndarray
    frame: np.ndarray
    uv: np.ndarray
    n_points: int
    ids: np.ndarray | None = None

    @property
    def point_ids(self) -> np.ndarray:
        """Each point's index in the first tracks of its line of subsets."""
        return np.arange(self.n_points) if self.ids is None else self.ids

    def subset(self, observations: np.ndarray) -> PointTracks:
        """The tracks with only the observations where ``observations`` (a boolean mask) is set, points
        renumbered and those left without an observation dropped."""
        point, frame, uv = self.point[observations], self.frame[observations], self.uv[observations]
        kept, point = np.unique(point, return_inverse=True)
        order = np.argsort(point, kind="stable")
        return PointTracks(point[order], frame[order], uv[order], len(kept), self.point_ids[kept])

    def lengths(self) -> np.ndarray:
        """Observations per point."""
        return np.bincount(self.point, minlength=self.n_points)

    def spans(self) -> list[tuple[int, int]]:
        """Each point's first observation and number of observations."""
        lengths = self.lengths()
        return list(zip(np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths))


@dataclass
class GlobalBAResult:
    """What the global bundle adjustment did.

    Attributes:
        c2w: ``[N, 4, 4]`` adjusted camera-to-world poses.
        depth_ratio: ``[N]`` per frame, the median ratio of its points' z-depth after to before the adjustment
            (the local change of scale; interpolated where a frame has no observation).
        observations: ``[N]`` observations per frame.
        n_points: points adjusted.
        n_far_points: of those, the far points (:func:`usable_tracks`).
        iterations: Levenberg-Marquardt iterations run.
        error_before_px, error_after_px: median reprojection error at the tracker's and the adjusted poses, pixels.
        error_gate_px: the error gate the point tracks passed (:func:`error_gate`), pixels.
        resected: frames between adjusted ones posed on the adjusted points (:func:`_pose_between`).
        step_uncertainty: ``[N]`` per frame, how well the footage determines its translation
            (:func:`step_uncertainty`; above 1 it does not).
        weak_links: steps between adjusted frames that too few points span, held at the tracker's relative pose
            (:func:`weak_links`).
    """

    c2w: np.ndarray
    depth_ratio: np.ndarray
    observations: np.ndarray
    n_points: int
    n_far_points: int
    iterations: int
    error_before_px: float
    error_after_px: float
    error_gate_px: float
    resected: int
    step_uncertainty: np.ndarray
    weak_links: int = 0

    @property
    def n_translation_undetermined(self) -> int:
        """Frames whose step the footage leaves open (:data:`UNDETERMINED_STEP`)."""
        return int((self.step_uncertainty > UNDETERMINED_STEP).sum())


def track_corners(frames: FrameSet, config: GlobalBAConfig) -> PointTracks:
    """Follow corners through the frames in order (Lucas-Kanade, forward-backward checked), topping them up
    to ``config.corners`` in each frame where tracks were lost."""
    lk = dict(
        winSize=LK_WINDOW,
        maxLevel=3,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, LK_ITERATIONS, LK_EPSILON_PX),
    )
    points, frame_ids, uvs = [], [], []
    corners = np.zeros((0, 2), np.float32)
    ids = np.zeros(0, np.int64)
    next_id, previous = 0, None
    for k in progress.track(range(len(frames)), "point tracks", total=len(frames)):
        gray = cv2.cvtColor(frames.read(k), cv2.COLOR_RGB2GRAY)
        if previous is not None and len(corners):
            moved, ok, _ = cv2.calcOpticalFlowPyrLK(previous, gray, corners[:, None], None, **lk)
            back, ok_back, _ = cv2.calcOpticalFlowPyrLK(gray, previous, moved, None, **lk)
            moved = moved[:, 0]
            round_trip = np.linalg.norm(back[:, 0] - corners, axis=1)
            inside = (
                (moved[:, 0] >= 0)
                & (moved[:, 1] >= 0)
                & (moved[:, 0] <= frames.width - 1)
                & (moved[:, 1] <= frames.height - 1)
            )
            keep = (ok[:, 0] == 1) & (ok_back[:, 0] == 1) & (round_trip < config.fb_threshold_px) & inside
            corners, ids = moved[keep], ids[keep]
        new = _new_corners(gray, corners, config.corners - len(corners))
        corners = np.concatenate([corners, new])
        ids = np.concatenate([ids, np.arange(next_id, next_id + len(new))])
        next_id += len(new)
        points.append(ids.copy())
        frame_ids.append(np.full(len(ids), k))
        uvs.append(corners.astype(np.float64) + 0.5)  # OpenCV puts pixel centres at integers
        previous = gray
    tracks = PointTracks(np.concatenate(points), np.concatenate(frame_ids), np.concatenate(uvs), next_id)
    return tracks.subset(np.ones(len(tracks.point), bool))  # sorted by point


def _new_corners(gray: np.ndarray, existing: np.ndarray, wanted: int) -> np.ndarray:
    """Up to ``wanted`` corners (OpenCV pixel coordinates) away from the ``existing`` ones."""
    if wanted < 1:
        return np.zeros((0, 2), np.float32)
    mask = np.full(gray.shape, 255, np.uint8)
    for x, y in existing:
        cv2.circle(mask, (int(x), int(y)), CORNER_SPACING_PX, 0, -1)
    found = cv2.goodFeaturesToTrack(gray, wanted, 0.01, CORNER_SPACING_PX, mask=mask, blockSize=5)
    return np.zeros((0, 2), np.float32) if found is None else found[:, 0].astype(np.float32)


def triangulate(c2w: np.ndarray, tracks: PointTracks, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Each track's point nearest to all its rays (least squares), and its parallax: the largest angle between
    one of its rays and their mean, degrees."""
    d = np.einsum("nij,nj->ni", c2w[tracks.frame, :3, :3], backproject(tracks.uv, np.ones(len(tracks.uv)), K))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centres = c2w[tracks.frame, :3, 3]
    across = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projects onto the plane normal to each ray
    A = np.zeros((tracks.n_points, 3, 3))
    b = np.zeros((tracks.n_points, 3))
    np.add.at(A, tracks.point, across)
    np.add.at(b, tracks.point, np.einsum("nij,nj->ni", across, centres))
    X = np.linalg.solve(A + 1e-9 * np.eye(3), b[..., None])[..., 0]
    mean = np.zeros((tracks.n_points, 3))
    np.add.at(mean, tracks.point, d)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True) + 1e-12
    angle = np.degrees(np.arccos(np.clip((d * mean[tracks.point]).sum(1), -1.0, 1.0)))
    parallax = np.zeros(tracks.n_points)
    np.maximum.at(parallax, tracks.point, angle)
    return X, parallax


def reprojection(w2c: np.ndarray, X: np.ndarray, tracks: PointTracks, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``[n, 3]`` and reprojection residuals ``[n, 2]`` (projection minus observation, pixels)."""
    P = np.einsum("nij,nj->ni", w2c[tracks.frame, :3, :3], X[tracks.point]) + w2c[tracks.frame, :3, 3]
    return P, project(P, K)[0] - tracks.uv


def _thin(tracks: PointTracks, most: int) -> PointTracks:
    """At most ``most`` observations per track, evenly spaced from its first to its last."""
    keep = np.zeros(len(tracks.point), bool)
    for start, length in tracks.spans():
        picks = (
            np.unique(np.round(np.linspace(0, length - 1, most)).astype(int)) if length > most else np.arange(length)
        )
        keep[start + picks] = True
    return tracks.subset(keep)


@dataclass
class UsableTracks:
    """The tracks worth adjusting (:func:`usable_tracks`).

    Attributes:
        tracks: their observations, thinned to ``max_observations`` per track.
        points: ``[n_points, 3]`` starting world points.
        far: ``[n_points]`` whether a point started at a median depth rather than triangulated.
        gate: the error gate they passed (:func:`error_gate`), pixels.
    """

    tracks: PointTracks
    points: np.ndarray
    far: np.ndarray
    gate: float


def usable_tracks(c2w: np.ndarray, tracks: PointTracks, K: Intrinsics, config: GlobalBAConfig) -> UsableTracks:
    """The tracks worth adjusting and their starting points: long enough, in front of every camera and within
    the gate (:func:`error_gate`) of every observation at the given poses. Those with enough parallax are
    triangulated; the rest are far points (``config.far_points``) where at least :data:`MIN_POINTS` are, and
    dropped where not."""
    tracks = tracks.subset(tracks.lengths()[tracks.point] >= config.min_track)
    X, parallax = triangulate(c2w, tracks, K)
    w2c = invert_pose(c2w)
    P, r = reprojection(w2c, X, tracks, K)
    with_parallax = parallax >= config.min_parallax_deg
    far = ~with_parallax
    start = _at_median_depth(c2w, P[:, 2], tracks, K, with_parallax, far) if config.far_points else None
    if start is None:
        far[:] = False
    else:
        X[far] = start
        P, r = reprojection(w2c, X, tracks, K)
    error = np.where(P[:, 2] > 0, np.linalg.norm(r, axis=1), np.inf)
    largest = np.zeros(tracks.n_points)
    np.maximum.at(largest, tracks.point, error)
    # The gate measures the tracker's poses on triangulated tracks: a far point's error holds its depth guess's too.
    gate = error_gate(largest[with_parallax], config)
    good = (largest <= gate) & (with_parallax | far)
    tracks = tracks.subset(good[tracks.point])
    return UsableTracks(_thin(tracks, config.max_observations), X[good], far[good], gate)


def _at_median_depth(
    c2w: np.ndarray, z: np.ndarray, tracks: PointTracks, K: Intrinsics, triangulated: np.ndarray, wanted: np.ndarray
) -> np.ndarray | None:
    """Points for the ``wanted`` tracks on their first ray, at the median z-depth (``z``, per observation) of the
    ``triangulated`` points' observations in front of their cameras (one depth for the whole sequence; each frame's
    own median did no better, docs/track.md); None where fewer than :data:`MIN_POINTS` triangulated points are."""
    in_front = triangulated[tracks.point] & (z > 0)
    if len(np.unique(tracks.point[in_front])) < MIN_POINTS:
        return None
    depth = float(np.median(z[in_front]))
    first = np.array([start for start, _ in tracks.spans()], dtype=np.int64)[wanted]
    frame = tracks.frame[first]
    rays = backproject(tracks.uv[first], np.full(len(first), depth), K)
    return np.einsum("nij,nj->ni", c2w[frame, :3, :3], rays) + c2w[frame, :3, 3]


def error_gate(largest: np.ndarray, config: GlobalBAConfig) -> float:
    """The reprojection error, at the tracker's poses, beyond which a track is taken for a mismatch, pixels.

    ``largest`` holds each candidate track's largest error. Where the tracker's poses are exact to a fraction of
    a pixel the gate is ``max_error_px``. Where they are not (hand-held real footage), a right track is as far off
    as the poses are, and a fixed gate would keep only the tracks that agree with the tracker's errors; the gate
    then follows the spread, ``error_gate_ratio`` times the median track's largest error, up to
    ``max_error_gate_px``, beyond which the Cauchy-robust adjustment no longer pulls a track in (docs/track.md).
    """
    finite = largest[np.isfinite(largest)]
    spread = float(np.median(finite)) if len(finite) else 0.0
    return float(np.clip(config.error_gate_ratio * spread, config.max_error_px, config.max_error_gate_px))


def _jacobians(w2c: np.ndarray, P: np.ndarray, tracks: PointTracks, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Residual Jacobians ``[n, 2, 6]`` for a left twist ``(rho, omega)`` of the observing camera's w2c, and
    ``[n, 2, 3]`` for the world point."""
    d_proj = projection_jacobian(P, K)
    return d_proj @ twist_jacobian(P), d_proj @ w2c[tracks.frame, :3, :3]


class _ReducedSystem:
    """The Schur complement of the points in the damped normal equations, built from per-observation blocks.

    Every pair of observations of one point couples their cameras; the pairs are fixed by the tracks, so their
    indices are computed once.
    """

    def __init__(self, tracks: PointTracks, slot: np.ndarray):
        self.tracks = tracks
        self.n = int(slot.max()) + 1 if (slot >= 0).any() else 0
        first, second = [], []
        for start, length in tracks.spans():
            o = np.arange(start, start + length)
            a, b = np.meshgrid(o, o, indexing="ij")
            first.append(a.ravel())
            second.append(b.ravel())
        first, second = np.concatenate(first), np.concatenate(second)
        free = slot[tracks.frame] >= 0
        both = free[first] & free[second]
        self.first, self.second = torch.from_numpy(first[both]), torch.from_numpy(second[both])
        cameras = torch.from_numpy(slot[tracks.frame])
        self.free = torch.from_numpy(free)
        self.cameras = cameras
        # The reduced system is sparse: cameras couple only through shared points, and corner tracks are
        # sequential. Only the 6x6 blocks of coupled cameras are stored (a dense system grew with the square of
        # the adjusted frames: about 100 MB of copies at 333 of them), each at its slot of ``blocks``.
        own_block = cameras[self.free] * (self.n + 1)  # block (c, c) of the n x n grid of 6x6 blocks
        pair_block = cameras[self.first] * self.n + cameras[self.second]
        block, slot_of = torch.unique(torch.cat([own_block, pair_block]), return_inverse=True)
        self.own_slot, self.pair_slot = slot_of[: len(own_block)], slot_of[len(own_block) :]
        self.n_blocks = len(block)
        row, col = (block // max(self.n, 1)).numpy(), (block % max(self.n, 1)).numpy()
        i, j = (index.ravel() for index in np.meshgrid(np.arange(6), np.arange(6), indexing="ij"))
        self.rows = (6 * row[:, None] + i).ravel()  # entry (i, j) of a block is its value 6 i + j
        self.cols = (6 * col[:, None] + j).ravel()

    def solve(
        self,
        Jc,
        Jp,
        weights,
        residuals,
        damping: float,
        prior: tuple[scipy.sparse.csc_matrix, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The damped Gauss-Newton step: camera twists ``[n_free, 6]`` and point updates ``[n_points, 3]``;
        ``prior`` adds a cameras-only term's normal equations (its Hessian and gradient)."""
        S, g, (point, W, H_pp_inv, g_p) = self._reduce(Jc, Jp, weights, residuals, damping)
        if prior is not None:
            S, g = S + prior[0], g + torch.from_numpy(prior[1])
        d_cam = -torch.from_numpy(np.atleast_1d(scipy.sparse.linalg.spsolve(S, g.numpy())))
        per_observation = torch.zeros(len(point), 6, dtype=torch.float64)
        per_observation[self.free] = d_cam.reshape(-1, 6)[self.cameras[self.free]]
        coupled = torch.zeros(self.tracks.n_points, 3, dtype=torch.float64).index_add_(
            0, point, (W.transpose(1, 2) @ per_observation[:, :, None])[..., 0]
        )
        d_point = -(H_pp_inv @ (g_p + coupled)[:, :, None])[..., 0]
        return d_cam.reshape(-1, 6).numpy(), d_point.numpy()

    def matrix(self, Jc, Jp, weights) -> scipy.sparse.csc_matrix:
        """The undamped reduced camera matrix ``[6 n_free, 6 n_free]`` of the observations alone."""
        return self._reduce(Jc, Jp, weights, np.zeros((len(Jc), 2)), 0.0)[0]

    def _reduce(self, Jc, Jp, weights, residuals, damping: float):
        """The reduced camera matrix, the reduced gradient, and what back-substitution needs."""
        point = torch.from_numpy(self.tracks.point)
        Jc, Jp = torch.from_numpy(Jc), torch.from_numpy(Jp)
        w, r = torch.from_numpy(weights), torch.from_numpy(residuals)
        Jc = Jc * self.free[:, None, None]
        Jp_w = Jp * w[:, None, None]
        H_pp = torch.zeros(self.tracks.n_points, 3, 3, dtype=torch.float64).index_add_(
            0, point, Jp.transpose(1, 2) @ Jp_w
        )
        g_p = torch.zeros(self.tracks.n_points, 3, dtype=torch.float64).index_add_(
            0, point, (Jp_w.transpose(1, 2) @ r[:, :, None])[..., 0]
        )
        W = Jc.transpose(1, 2) @ Jp_w  # [n, 6, 3] camera-point coupling of each observation
        g_c = (Jc.transpose(1, 2) @ (w[:, None] * r)[:, :, None])[..., 0]
        # Marquardt damping of the full system, H + damping * diag(H), before the points are eliminated.
        H_pp = (
            H_pp
            + damping * torch.diag_embed(torch.diagonal(H_pp, dim1=1, dim2=2))
            + 1e-9 * torch.eye(3, dtype=torch.float64)
        )
        H_pp_inv = torch.linalg.inv(H_pp)
        WH = W @ H_pp_inv[point]  # [n, 6, 3]
        n, size = self.n, 6 * self.n
        blocks = torch.zeros(self.n_blocks, 36, dtype=torch.float64)
        # The cameras' own blocks: each free observation's J_c^T w J_c; then minus W H^-1 W^T over pairs sharing
        # a point.
        own = (Jc.transpose(1, 2) @ (Jc * w[:, None, None]))[self.free]
        own = own + damping * torch.diag_embed(torch.diagonal(own, dim1=1, dim2=2))  # diag(H_cc) is the sum of these
        blocks.index_add_(0, self.own_slot, own.reshape(-1, 36))
        # The pair products in chunks: formed at once they are the step's largest temporaries (288 bytes a pair).
        for lo in range(0, len(self.first), PAIR_CHUNK):
            first, second = self.first[lo : lo + PAIR_CHUNK], self.second[lo : lo + PAIR_CHUNK]
            coupling = WH[first] @ W[second].transpose(1, 2)
            blocks.index_add_(0, self.pair_slot[lo : lo + PAIR_CHUNK], coupling.reshape(-1, 36), alpha=-1)
        S = scipy.sparse.csc_matrix((blocks.numpy().ravel(), (self.rows, self.cols)), shape=(size, size))
        S = S + 1e-9 * scipy.sparse.identity(size, format="csc")
        reduced = g_c - (WH @ g_p[point][:, :, None])[..., 0]
        g = (
            torch.zeros(n, 6, dtype=torch.float64)
            .index_add_(0, self.cameras[self.free], reduced[self.free])
            .reshape(-1)
        )
        return S, g, (point, W, H_pp_inv, g_p)


def weak_links(tracks: PointTracks, posed: np.ndarray, min_points: int) -> np.ndarray:
    """Frame pairs ``[m, 2]`` whose relative pose the adjustment holds: each step between consecutive ``posed``
    frames that fewer than ``min_points`` point tracks span (on a sequential track a step is fixed only by the
    points seen on both sides of it), and the two steps that reach one frame further across it."""
    frames = np.nonzero(posed)[0]
    if len(frames) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    first = np.full(tracks.n_points, np.iinfo(np.int64).max)
    last = np.full(tracks.n_points, -1)
    np.minimum.at(first, tracks.point, tracks.frame)
    np.maximum.at(last, tracks.point, tracks.frame)
    a, b = frames[:-1], frames[1:]
    spanning = np.concatenate(  # in chunks: links x points booleans grow with the square of a long walk
        [
            ((first[None] <= a[lo : lo + 256, None]) & (last[None] >= b[lo : lo + 256, None])).sum(1)
            for lo in range(0, len(a), 256)
        ]
    )
    weak = np.nonzero(spanning < min_points)[0]
    # The relative pose a -> b alone leaves each side free to scale about its own end of the cut; a -> (the frame
    # after b) and (the frame before a) -> b fix the two scales.
    pairs = [(a[k], b[k]) for k in weak]
    pairs += [(a[k], b[k + 1]) for k in weak if k + 1 < len(b)]
    pairs += [(a[k - 1], b[k]) for k in weak if k > 0]
    return np.array(sorted(set(pairs)), dtype=np.int64).reshape(-1, 2)


class _LinkPrior:
    """The tracker's relative pose held across weak links (:func:`weak_links`).

    The residual is the left error ``log(T_ab T_ref^-1)`` of the relative pose ``T_ab = w2c_b c2w_a`` (twist
    ``(rho, omega)``), in standard deviations (:data:`LINK_SIGMA_DEG`, :data:`LINK_SIGMA_STEP`) scaled to the
    reprojection errors' units. The few points that span such a link cannot fix its 7 degrees of freedom; without
    it the frames after a fast turn are free to turn and rescale as a block.
    """

    def __init__(self, w2c: np.ndarray, links: np.ndarray, slot: np.ndarray, typical_step: float, scale_px: float):
        self.a, self.b, self.slot = links[:, 0], links[:, 1], slot
        reference = self._relative(w2c)
        self.reference_inverse = invert_pose(reference)
        step = np.maximum(np.linalg.norm(reference[:, :3, 3], axis=1), max(typical_step, 1e-12))
        self.sigma = (
            np.concatenate(
                [
                    LINK_SIGMA_STEP * np.repeat(step[:, None], 3, 1),
                    np.full((len(step), 3), np.radians(LINK_SIGMA_DEG)),
                ],
                axis=1,
            )
            / scale_px
        )

    def _relative(self, w2c: np.ndarray) -> np.ndarray:
        return w2c[self.b] @ invert_pose(w2c[self.a])

    def residuals(self, w2c: np.ndarray) -> np.ndarray:
        return se3_log(self._relative(w2c) @ self.reference_inverse) / self.sigma

    def cost(self, w2c: np.ndarray, scale_px: float) -> float:
        return float((self.residuals(w2c) ** 2).sum() / scale_px**2)

    def normal_equations(self, w2c: np.ndarray) -> tuple[scipy.sparse.csc_matrix, np.ndarray]:
        """Gauss-Newton Hessian ``[6 m, 6 m]`` and gradient ``[6 m]`` over the free cameras' left twists of w2c,
        in the reduced system's units (unweighted J^T J and J^T r)."""
        m = int(self.slot.max()) + 1
        e = self.residuals(w2c)
        T = self._relative(w2c)
        R, t = T[:, :3, :3], T[:, :3, 3]
        # Left twists xi_a, xi_b of w2c_a, w2c_b move T_ab by exp(xi_b) exp(-Ad(T_ab) xi_a) T_ab.
        adjoint = np.zeros((len(T), 6, 6))
        adjoint[:, :3, :3], adjoint[:, 3:, 3:], adjoint[:, :3, 3:] = R, R, hat(t) @ R
        J_a = -adjoint / self.sigma[:, :, None]
        J_b = np.broadcast_to(np.eye(6), adjoint.shape) / self.sigma[:, :, None]
        rows, cols, values = [], [], []
        g = np.zeros((m, 6))
        i, j = (index.ravel() for index in np.meshgrid(np.arange(6), np.arange(6), indexing="ij"))
        for frame_1, J_1 in ((self.a, J_a), (self.b, J_b)):
            slot_1 = self.slot[frame_1]
            free_1 = slot_1 >= 0
            np.add.at(g, slot_1[free_1], np.einsum("nki,nk->ni", J_1, e)[free_1])
            for frame_2, J_2 in ((self.a, J_a), (self.b, J_b)):
                slot_2 = self.slot[frame_2]
                both = free_1 & (slot_2 >= 0)
                rows.append((6 * slot_1[both, None] + i).ravel())
                cols.append((6 * slot_2[both, None] + j).ravel())
                values.append(np.einsum("nki,nkj->nij", J_1[both], J_2[both]).ravel())
        H = scipy.sparse.csc_matrix(
            (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(6 * m, 6 * m)
        )
        return H, g.ravel()


def _link_prior(w2c: np.ndarray, links: np.ndarray | None, slot: np.ndarray, scale_px: float) -> _LinkPrior | None:
    """The prior on ``links`` at ``w2c``'s relative poses, its steps measured against the adjusted frames' median."""
    if links is None or not len(links):
        return None
    frames = np.nonzero(slot >= 0)[0]
    steps = np.linalg.norm((w2c[frames[1:]] @ invert_pose(w2c[frames[:-1]]))[:, :3, 3], axis=1)
    return _LinkPrior(w2c, links, slot, float(np.median(steps)) if len(steps) else 0.0, scale_px)


def _robust_cost(w2c, X, tracks, K, scale, active) -> tuple[float, np.ndarray, np.ndarray]:
    """The Cauchy cost over the active observations, the camera-frame points and the residuals."""
    P, r = reprojection(w2c, X, tracks, K)
    squared = np.where(P[:, 2] > 1e-6, (r**2).sum(1), np.inf)
    squared = np.where(np.isfinite(squared), squared, 1e6)  # behind the camera: a large, finite penalty
    return float((np.log1p(squared / scale**2) * active).sum()), P, r


def _exploded(P: np.ndarray, r: np.ndarray, tracks: PointTracks, active: np.ndarray) -> np.ndarray:
    """Active points that a step put behind or next to one of their cameras (a far point's depth is nearly free)."""
    bad = (~(P[:, 2] > 1e-6) | ~((r**2).sum(1) < EXPLODED_PX**2)) & (active > 0)
    out = np.zeros(tracks.n_points, bool)
    out[tracks.point[bad]] = True
    return out


def _refine_points(w2c, X, tracks, K, scale, active, cost, r, P, steps: int = POINT_STEPS):
    """A few Gauss-Newton steps on the points alone, the poses held (embedded point iterations): each point is
    its own 3x3 problem, and re-centring the points lets the next joint step go further."""
    point = torch.from_numpy(tracks.point)
    for _ in range(steps):
        w = torch.from_numpy(active / (1.0 + (r**2).sum(1) / scale**2))
        Jp = torch.from_numpy(projection_jacobian(P, K) @ w2c[tracks.frame, :3, :3])
        Jp_w = Jp * w[:, None, None]
        H = torch.zeros(tracks.n_points, 3, 3, dtype=torch.float64).index_add_(0, point, Jp.transpose(1, 2) @ Jp_w)
        g = torch.zeros(tracks.n_points, 3, dtype=torch.float64).index_add_(
            0, point, (Jp_w.transpose(1, 2) @ torch.from_numpy(r)[:, :, None])[..., 0]
        )
        step = -torch.linalg.solve(H + 1e-9 * torch.eye(3, dtype=torch.float64), g).numpy()
        trial_cost, P_trial, r_trial = _robust_cost(w2c, X + step, tracks, K, scale, active)
        if not trial_cost < cost:
            break
        X, cost, P, r = X + step, trial_cost, P_trial, r_trial
    return X, cost, P, r


def bundle_adjust(
    c2w: np.ndarray,
    X: np.ndarray,
    tracks: PointTracks,
    K: Intrinsics,
    config: GlobalBAConfig,
    adjusted: np.ndarray,
    links: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Levenberg-Marquardt on poses (those where ``adjusted``) and points, the relative poses of ``links``
    (``[m, 2]`` frame pairs, :func:`weak_links`) held near ``c2w``'s; returns c2w, points, iterations."""
    w2c = invert_pose(c2w)
    slot = np.full(len(c2w), -1)
    slot[adjusted] = np.arange(int(adjusted.sum()))
    system = _ReducedSystem(tracks, slot)
    scale = config.cauchy_px
    prior = _link_prior(w2c, links, slot, scale)

    def link_cost(w2c: np.ndarray) -> float:
        return prior.cost(w2c, scale) if prior is not None else 0.0

    active = np.ones(len(tracks.point))
    cost, P, r = _robust_cost(w2c, X, tracks, K, scale, active)
    held = link_cost(w2c)
    damping, done = 1e-3, 0
    frames = np.nonzero(adjusted)[0]
    for done in range(1, config.iterations + 1):
        weights = active / (1.0 + (r**2).sum(1) / scale**2)  # Cauchy IRLS weights
        Jc, Jp = _jacobians(w2c, P, tracks, K)
        # The Cauchy cost log(1 + r^2 / s^2) has the Gauss-Newton model (w / s^2) r^2; the links' is e^2 / s^2.
        equations = prior.normal_equations(w2c) if prior is not None else None
        improved = False
        while damping < 1e4:
            d_cam, d_point = system.solve(Jc, Jp, weights, r, damping, equations)
            trial = w2c.copy()
            trial[frames] = se3_exp(d_cam) @ w2c[frames]
            X_trial = X + d_point
            trial_cost, P_trial, r_trial = _robust_cost(trial, X_trial, tracks, K, scale, active)
            exploded = _exploded(P_trial, r_trial, tracks, active)
            if exploded.any():
                # One such point can outweigh the whole step's gain: it leaves the adjustment, and the step is retried.
                active = active * ~exploded[tracks.point]
                weights = weights * active
                cost, P, r = _robust_cost(w2c, X, tracks, K, scale, active)
                continue
            trial_held = link_cost(trial)
            if trial_cost + trial_held < cost + held:
                X_trial, trial_cost, P_trial, r_trial = _refine_points(
                    trial, X_trial, tracks, K, scale, active, trial_cost, r_trial, P_trial
                )
                gain = (cost + held - trial_cost - trial_held) / max(cost + held, 1e-12)
                w2c, X, cost, held, P, r = trial, X_trial, trial_cost, trial_held, P_trial, r_trial
                damping = max(damping / 3, MIN_DAMPING)  # /10 oscillates: the next step fails and costs a solve
                improved = True
                break
            damping *= 10
        if log.isEnabledFor(logging.DEBUG):
            log.debug(
                "global bundle adjustment iteration %d: cost %.6g (links %.3g), damping %.0e, %d points left out",
                done,
                cost + held,
                held,
                damping,
                int(tracks.n_points - len(np.unique(tracks.point[active > 0]))),
            )
        if not improved or gain < config.tolerance:
            break
    return orthonormalize(invert_pose(w2c)), X, done


def _follow(c2w_before: np.ndarray, c2w_after: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Frames not adjusted move by a blend of the corrections of the nearest adjusted frames on each side."""
    out = c2w_after.copy()
    anchors = np.nonzero(moved)[0]
    correction = c2w_after @ invert_pose(c2w_before)
    for k in np.nonzero(~moved)[0]:
        lower, upper = anchors[anchors < k], anchors[anchors > k]
        if not len(lower) and not len(upper):
            continue
        if not len(lower) or not len(upper):
            out[k] = correction[(upper if len(upper) else lower)[0 if len(upper) else -1]] @ c2w_before[k]
            continue
        lo, hi = lower[-1], upper[0]
        out[k] = blend_poses(correction[lo] @ c2w_before[k], correction[hi] @ c2w_before[k], (k - lo) / (hi - lo))
    return out


def _resect(
    w2c: np.ndarray, X: np.ndarray, uv: np.ndarray, K: Intrinsics, scale: float
) -> tuple[np.ndarray, float, float]:
    """One camera's w2c posed on fixed points by Levenberg-Marquardt on the Cauchy-robust reprojection error,
    from ``w2c``; returns the pose, and the median reprojection error before and after, pixels."""
    seen = PointTracks(np.arange(len(X)), np.zeros(len(X), dtype=np.int64), uv, len(X))
    pose = w2c[None]
    everyone = np.ones(len(X))
    cost, P, r = _robust_cost(pose, X, seen, K, scale, everyone)
    start_error = float(np.median(np.linalg.norm(r, axis=1)))
    damping = 1e-3
    for _ in range(RESECT_ITERATIONS):
        weights = 1.0 / (1.0 + (r**2).sum(1) / scale**2)
        J = _jacobians(pose, P, seen, K)[0]
        H = np.einsum("nki,n,nkj->ij", J, weights, J)
        g = np.einsum("nki,n,nk->i", J, weights, r)
        while damping < 1e4:
            step = -np.linalg.solve(H + damping * np.diag(np.diag(H)) + 1e-9 * np.eye(6), g)
            trial = (se3_exp(step) @ pose[0])[None]
            trial_cost, P_trial, r_trial = _robust_cost(trial, X, seen, K, scale, everyone)
            if trial_cost < cost:
                gain = (cost - trial_cost) / max(cost, 1e-12)
                pose, cost, P, r = trial, trial_cost, P_trial, r_trial
                damping = max(damping / 3, MIN_DAMPING)
                break
            damping *= 10
        else:  # no step lowered the cost
            break
        if gain < 1e-6:
            break
    return pose[0], start_error, float(np.median(np.linalg.norm(r, axis=1)))


def _pose_between(
    c2w: np.ndarray,
    moved: np.ndarray,
    corners: PointTracks,
    tracks: PointTracks,
    X: np.ndarray,
    K: Intrinsics,
    config: GlobalBAConfig,
    gate: float,
) -> tuple[np.ndarray, int]:
    """Frames between adjusted ones posed on the adjusted points they see (their corners are tracked through every
    frame), each from its followed pose; a frame keeps that pose where it sees fewer than
    ``config.min_frame_observations`` of the points, or where the solve does not bring its median error within
    ``gate``. The tracker's steps between adjusted frames are less exact than the points (docs/track.md)."""
    out = c2w.copy()
    index_of = np.full(int(corners.point_ids.max()) + 1, -1)
    index_of[tracks.point_ids] = np.arange(tracks.n_points)
    point_of = index_of[corners.point_ids[corners.point]]
    # The usable observations grouped by frame once (stable: each frame's stay in point order).
    usable = np.nonzero(point_of >= 0)[0]
    usable = usable[np.argsort(corners.frame[usable], kind="stable")]
    starts = np.searchsorted(corners.frame[usable], np.arange(len(c2w) + 1))
    resected = 0
    for k in np.nonzero(~moved)[0]:
        mine = usable[starts[k] : starts[k + 1]]
        if len(mine) < config.min_frame_observations:
            continue
        w2c, before, after = _resect(invert_pose(c2w[k]), X[point_of[mine]], corners.uv[mine], K, config.cauchy_px)
        if after <= min(before, gate):
            out[k] = orthonormalize(invert_pose(w2c))
            resected += 1
    return out, resected


def step_uncertainty(
    c2w: np.ndarray,
    X: np.ndarray,
    tracks: PointTracks,
    K: Intrinsics,
    config: GlobalBAConfig,
    adjusted: np.ndarray,
    posed: np.ndarray,
    links: np.ndarray | None = None,
) -> np.ndarray:
    """Per frame, the standard deviation of the camera's step between the adjusted frames around it, over the
    step's length, at the adjustment's optimum (``c2w``, ``X``).

    The covariance is the inverse of the undamped reduced camera system, scaled by the residuals' own spread (a
    reprojection error of 1 px is not assumed; at least :data:`MIN_SIGMA_PX`), given the scale; only the blocks of
    each camera and its predecessor are formed, by solving for their columns. A step whose uncertainty exceeds its
    length (above 1) is one whose direction and size the footage leaves open (a camera turning with little
    parallax), whatever the tracker's states say. The pair of held gauge frames has none: its frames, and those
    before the first adjusted one, take the nearest interval's value, as frames between adjusted ones take theirs.
    Points with too little parallax never enter the adjustment, so a camera turning in place with no usable point
    has no adjustment and no uncertainty at all.

    Args:
        adjusted: ``[N]`` the frames adjusted as free cameras.
        posed: ``[N]`` those and the gauge frames, held in the adjustment.
        links: ``[m, 2]`` the weak links whose relative poses the adjustment held (:func:`weak_links`).
    """
    n = len(c2w)
    slot = np.full(n, -1)
    slot[adjusted] = np.arange(int(adjusted.sum()))
    w2c = invert_pose(c2w)
    P, r = reprojection(w2c, X, tracks, K)
    squared = (r**2).sum(1)
    weights = np.where(P[:, 2] > 1e-6, 1.0 / (1.0 + squared / config.cauchy_px**2), 0.0)
    Jc, Jp = _jacobians(w2c, P, tracks, K)
    S = _ReducedSystem(tracks, slot).matrix(Jc, Jp, weights)
    prior = _link_prior(w2c, links, slot, config.cauchy_px)
    if prior is not None:
        S = S + prior.normal_equations(w2c)[0]
    sigma = max(float(np.median(np.sqrt(squared[weights > 0]))) / MEDIAN_NORM_PER_SIGMA, MIN_SIGMA_PX)
    lu = scipy.sparse.linalg.splu(S.tocsc())
    m = int(slot.max()) + 1
    # The scale is a gauge freedom the two held frames fix only as well as their distance is known: the covariance
    # is taken given the scale (conditioned on the cameras' component along a uniform scaling, rho = t).
    scaling = np.zeros(6 * m)
    scaling.reshape(m, 6)[:, :3] = w2c[adjusted, :3, 3]
    along = lu.solve(scaling)
    along_scaling = along / max(float(scaling @ along), 1e-300)
    own, with_previous = np.zeros((m, 6, 6)), np.zeros((m, 6, 6))  # Sigma_jj and Sigma_(j-1)j
    for lo in range(0, m, COVARIANCE_CHUNK):
        hi = min(m, lo + COVARIANCE_CHUNK)
        unit = np.zeros((6 * m, 6 * (hi - lo)))
        unit[6 * lo : 6 * hi] = np.eye(6 * (hi - lo))
        columns = lu.solve(unit)
        columns -= along_scaling[:, None] * (scaling @ columns)[None]
        for j in range(lo, hi):
            column = columns[:, 6 * (j - lo) : 6 * (j - lo) + 6]
            own[j] = column[6 * j : 6 * j + 6]
            if j:
                with_previous[j] = column[6 * (j - 1) : 6 * j]
    # A left twist (rho, omega) of w2c moves the camera centre by -R^T rho.
    frames = np.nonzero(posed)[0]
    values = []
    for a, b in zip(frames[:-1], frames[1:]):
        Ra, Rb = w2c[a, :3, :3], w2c[b, :3, :3]
        aa = own[slot[a]][:3, :3] if slot[a] >= 0 else np.zeros((3, 3))
        bb = own[slot[b]][:3, :3] if slot[b] >= 0 else np.zeros((3, 3))
        ab = with_previous[slot[b]][:3, :3] if slot[a] >= 0 and slot[b] == slot[a] + 1 else np.zeros((3, 3))
        cross = Ra.T @ ab @ Rb
        covariance = Rb.T @ bb @ Rb + Ra.T @ aa @ Ra - cross - cross.T
        length = np.linalg.norm(c2w[b, :3, 3] - c2w[a, :3, 3])
        held = slot[a] < 0 and slot[b] < 0
        values.append(np.nan if held else sigma * np.sqrt(max(np.trace(covariance), 0.0)) / max(length, 1e-12))
    out = np.full(n, np.nan)
    for k, (a, value) in enumerate(zip(frames[:-1], values)):
        out[a : frames[k + 1]] = value
    out[frames[-1] :] = values[-1] if values else np.nan
    known = np.isfinite(out)
    if known.any():  # the held pair's frames and those before the first adjusted one: the nearest interval's
        index = np.arange(n)
        out[~known] = out[known][np.abs(index[~known, None] - index[None, known]).argmin(1)]
    return out


def _depth_ratio(
    c2w_before: np.ndarray,
    c2w_after: np.ndarray,
    X_before: np.ndarray,
    X_after: np.ndarray,
    tracks: PointTracks,
    far: np.ndarray,
    K: Intrinsics,
    n: int,
) -> np.ndarray:
    z_before = reprojection(invert_pose(c2w_before), X_before, tracks, K)[0][:, 2]
    z_after = reprojection(invert_pose(c2w_after), X_after, tracks, K)[0][:, 2]
    ratio = np.full(n, np.nan)
    # A far point's starting depth is a guess, not the tracker's scale.
    valid = (z_before > 0) & (z_after > 0) & ~far[tracks.point]
    log_ratio = np.log(np.where(valid, z_after, 1.0) / np.where(valid, z_before, 1.0))
    for k in range(n):
        mine = valid & (tracks.frame == k)
        if mine.any():
            ratio[k] = np.median(log_ratio[mine])
    known = np.isfinite(ratio)
    if not known.any():
        return np.ones(n)
    ratio = np.interp(np.arange(n), np.nonzero(known)[0], ratio[known])
    return np.exp(ratio)


def _frames_to_adjust(c2w: np.ndarray, config: GlobalBAConfig) -> np.ndarray:
    """Every ``stride``-th frame, and sooner once the camera has turned by ``stride_turn_deg`` since the last one
    picked (in a fast turn two frames a stride apart share few points, and the translation between them is
    barely observed), and the last frame."""
    selected = np.zeros(len(c2w), bool)
    last = 0
    selected[0] = True
    for k in range(1, len(c2w)):
        turned = np.degrees(np.linalg.norm(so3_log(c2w[last, :3, :3].T @ c2w[k, :3, :3])))
        if k - last >= config.stride or turned >= config.stride_turn_deg:
            selected[k], last = True, k
    selected[-1] = True
    return selected


def refine_track(frames: FrameSet, c2w: np.ndarray, config: GlobalBAConfig) -> GlobalBAResult | None:
    """Adjust a whole track over point tracks; ``None`` when too few points or frames can take part.

    Only some frames are adjusted (:func:`_frames_to_adjust`), with their observations; the corners are still
    tracked through every frame, and the frames between move by a blend of the corrections on either side, then
    are posed on the adjusted points (:func:`_pose_between`).
    """
    K, n = frames.intrinsics, len(frames)
    corners = track_corners(frames, config)
    selected = _frames_to_adjust(c2w, config)
    raw = corners.subset(selected[corners.frame])
    usable = usable_tracks(c2w, raw, K, config)
    tracks, X, gate = usable.tracks, usable.points, usable.gate
    observations = np.bincount(tracks.frame, minlength=n)
    adjusted = observations >= config.min_frame_observations
    gauge = np.nonzero(adjusted)[0][:GAUGE_FRAMES]
    adjusted[gauge] = False
    if tracks.n_points < MIN_POINTS or not adjusted.any():
        log.info(
            "global bundle adjustment skipped: %d usable point tracks, %d frames with enough of them",
            tracks.n_points,
            adjusted.sum(),
        )
        return None
    before = float(np.median(np.linalg.norm(reprojection(invert_pose(c2w), X, tracks, K)[1], axis=1)))
    moved = adjusted.copy()
    moved[gauge] = True
    links = weak_links(tracks, moved, config.min_link_points)
    order = np.cumsum(moved)
    cuts = links[order[links[:, 1]] - order[links[:, 0]] == 1]
    if len(cuts):
        log.info(
            "global bundle adjustment: the tracker's relative pose held across %d step%s that fewer than %d points "
            "span (%s)",
            len(cuts),
            "" if len(cuts) == 1 else "s",
            config.min_link_points,
            ", ".join(f"{a}->{b}" for a, b in cuts[:5]) + (", ..." if len(cuts) > 5 else ""),
        )
    c2w_adjusted, X_after, iterations = bundle_adjust(c2w, X, tracks, K, config, adjusted, links)
    after = float(np.median(np.linalg.norm(reprojection(invert_pose(c2w_adjusted), X_after, tracks, K)[1], axis=1)))
    c2w_after = _follow(c2w, c2w_adjusted, moved)
    c2w_after, resected = _pose_between(c2w_after, moved, corners, tracks, X_after, K, config, gate)
    ratio = _depth_ratio(c2w, c2w_after, X, X_after, tracks, usable.far, K, n)
    uncertainty = step_uncertainty(c2w_adjusted, X_after, tracks, K, config, adjusted, moved, links)
    result = GlobalBAResult(
        c2w_after,
        ratio,
        observations,
        tracks.n_points,
        int(usable.far.sum()),
        iterations,
        before,
        after,
        gate,
        resected,
        uncertainty,
        len(cuts),
    )
    log.info(
        "global bundle adjustment: %d points (%d far; error gate %.1f px), %d observations in %d frames, "
        "%d iterations, median error %.3f -> %.3f px; %d frames between posed on the points",
        tracks.n_points,
        result.n_far_points,
        gate,
        len(tracks.point),
        int(moved.sum()),
        iterations,
        before,
        after,
        resected,
    )
    if result.n_translation_undetermined:
        log.warning(
            "the footage leaves the translation of %d of %d frames undetermined (the uncertainty of their step "
            "exceeds its length: a camera turning with little parallax); their rotations are measured",
            result.n_translation_undetermined,
            n,
        )
    return result
