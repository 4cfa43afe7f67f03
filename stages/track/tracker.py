"""Sequential FBA tracking: frame-to-frame alignment refined against a local map, with depth-scale consistency.

For each new frame b (previous frame a, last keyframe k):

1. a's confident, gradient-rich points are aligned into b by LM from several starts (constant velocity, coarse
   to fine and at the finer levels only; constant acceleration; the identity; ORB matches, at the finer levels,
   where those fail or in a fast turn), ranked by their finest-level cost on the points all of them keep in view.
2. The pose is refined against a local map: a's points and the last ``map_keyframes`` keyframes' points.
3. b's depth prior is fitted to the scale a's points predict (``inv = alpha * prior ** exponent + beta``).
   A prior whose shape disagrees with the map (log-log slope below ``shape_gate``) is not used: a's points
   are carried on instead (``prior_carried``).
4. At each new keyframe a windowed bundle adjustment (:mod:`.window`) refines the recent keyframes' poses,
   depth scales and the prior's shape; the frames between keyframes take a blend of their corrections.
5. A pair whose cost did not drop, with too few inliers, or whose motion jumps (unless ORB matches confirm a
   turn that sped up) is flagged and falls back to constant velocity; frames without usable depth are solved for
   rotation alone (rotation-only), and frames that cannot be aligned at all are relocalised against recent
   keyframes or marked lost.

Keyframes: when fewer than ``keyframe_overlap`` of k's points project into b, or the baseline or rotation
from k is too large. Why each step is as it is, with the measurements: docs/track.md.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from ..common import progress
from ..common.artifacts import LOST, ROTATION_ONLY, TRACKED, FrameReader
from ..common.camera import backproject, project
from ..common.frames import FrameSet
from ..common.geometry import (
    blend_poses,
    invert_pose,
    motion,
    orthonormalize,
    pixel_centres,
    transform_points,
)
from ..common.matching import OrbMatcher, best_rotation, homography_inliers
from .config import FBAConfig, LMConfig
from .fba import AlignResult, Prepared, align, prepare, sample, select_points, shared_costs
from .features import Level
from .window import WindowFrame, bundle_adjust

log = logging.getLogger("dpsr")

SAME_START_PX = 0.5  # starts closer than this (pixels) end in the same minimum at the finest level
TRANSLATION_DECAY = 0.9  # per frame posed without depth, the motion model's translation shrinks by this
COMPARABLE_INLIERS = 0.05  # inlier share below which a solve is not ranked on shared points, having too few
# From this turn a frame, a start from ORB matches joins the motion model's: a turn that speeds up leaves both
# motion-model starts degrees off, and the coarse level pulls them into wrong basins (measured: docs/track.md).
FAST_TURN_DEG = 3.0
# A pair whose turn the jump test flags is kept when ORB matches, an independent measurement, give its rotation
# to within this (degrees): a turn that keeps speeding up outruns the test's history of slower pairs.
FEATURE_AGREEMENT_DEG = 1.0
RELOCALISE_KEYFRAMES = 3  # keyframes a lost frame is tried against, newest first
FramePrior = np.ndarray | FrameReader  # [N, H, W], indexed by frame


@dataclass
class TrackResult:
    c2w: np.ndarray
    relative: np.ndarray  # [N, 4, 4] T_{k-1 -> k} (camera k-1 points to camera k); identity for frame 0
    converged: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    inlier_ratio: np.ndarray
    depth_scale: np.ndarray  # [N, 2] alpha, beta of inv_depth = alpha * prior ** exponent + beta
    depth_exponent: np.ndarray  # [N] the exponent each frame's prior was raised to
    prior_slope: np.ndarray  # [N] slope of log(prior) against the log inverse depths the map predicts in the frame
    prior_carried: np.ndarray  # [N] the prior's shape disagreed with the map: the frame carries the map's points on
    keyframe: np.ndarray
    state: np.ndarray  # [N] uint8: TRACKED, ROTATION_ONLY or LOST (see FRAME_STATES)

    @classmethod
    def start(cls, n: int, depth_scale: np.ndarray) -> TrackResult:
        """The result before tracking: identity poses, every frame tracked; ``depth_scale`` is filled in place."""
        eye = np.tile(np.eye(4), (n, 1, 1))
        return cls(
            c2w=eye,
            relative=eye.copy(),
            converged=np.ones(n, bool),
            cost=np.zeros(n),
            iterations=np.zeros(n, np.int64),
            inlier_ratio=np.ones(n),
            depth_scale=depth_scale,
            depth_exponent=np.ones(n),
            prior_slope=np.ones(n),
            prior_carried=np.zeros(n, bool),
            keyframe=np.zeros(n, bool),
            state=np.full(n, TRACKED, np.uint8),
        )


def _as_pose(T: torch.Tensor) -> np.ndarray:
    """A float32 solver pose as a rigid float64 transform."""
    return orthonormalize(T.double().numpy())


def motion_jumps(
    T_ab: np.ndarray,
    recent: list[tuple[float, float]],
    median_depth: float,
    config: FBAConfig,
    rotation_only: bool = False,
    stale: int = 1,
) -> bool:
    """Whether a pair's motion (translation, or rotation in degrees) jumps far beyond the median of the
    ``recent`` good pairs' motions; the margins keep a start from rest from being flagged. A rotation-only
    pair is tested on its rotation alone. ``stale``: frames since the last of ``recent``; the camera's motion
    can have changed unseen in between (a turn that began on a blank wall), so the margins grow with its
    square root, as a random walk's spread does."""
    if not recent:
        return False
    step, turn = np.median(np.array(recent[-5:]), axis=0)
    moved, turned = motion(T_ab)
    widen = np.sqrt(max(stale, 1))
    jumped = not rotation_only and moved > config.jump_factor * step + 0.02 * median_depth * widen
    return jumped or turned > config.jump_factor * turn + config.jump_rotation_deg * widen


def _decayed(T: np.ndarray) -> np.ndarray:
    """A motion whose translation fades by :data:`TRANSLATION_DECAY` (a frame posed without depth)."""
    T = T.copy()
    T[:3, 3] *= TRANSLATION_DECAY
    return T


def _rotation_part(T: np.ndarray) -> np.ndarray:
    R = np.eye(4)
    R[:3, :3] = T[:3, :3]
    return R


@dataclass
class _Anchor:
    """A frame's points, ready to be aligned into another frame."""

    index: int
    points: torch.Tensor
    refs: list[torch.Tensor]
    confs: list[torch.Tensor]
    median_depth: float
    exponent: float = 1.0  # the exponent of the prior the points were back-projected with
    has_depth: bool = True  # False: ``points`` are bearings (z = 1) and only a rotation can be solved from them


def _huber_lstsq(A: np.ndarray, y: np.ndarray, solution: np.ndarray, iterations: int = 5) -> np.ndarray:
    """``A @ solution ~ y`` by Huber IRLS from a start, the threshold scaled by the residuals' MAD (a few far
    points must not decide it)."""
    for _ in range(iterations):
        res = A @ solution - y
        delta = 1.345 * 1.4826 * max(float(np.median(np.abs(res))), 1e-9)
        w = np.sqrt(delta / np.maximum(np.abs(res), delta))
        solution = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)[0]
    return solution


def _robust_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Slope of the line ``y = s x + c`` by Huber IRLS."""
    A = np.stack([x, np.ones_like(x)], 1)
    return float(_huber_lstsq(A, y, np.linalg.lstsq(A, y, rcond=None)[0])[0])


class FeatureCache:
    """Each frame's image, feature levels and prepared maps, extracted once, the next frame's in a worker thread."""

    def __init__(self, frames: FrameSet, features) -> None:
        self.frames, self.features = frames, features
        self._extracted: dict[int, tuple[np.ndarray, list[Level], list[Prepared]]] = {}  # image, levels, maps
        self._ahead: dict[int, Future] = {}  # frames whose features a worker thread is extracting

    def _extract(self, k: int) -> tuple[np.ndarray, list[Level], list[Prepared]]:
        """Frame k's image, feature levels and prepared maps (pure: safe in the worker thread)."""
        image = self.frames.read_float(k)
        with torch.no_grad():  # grad mode is per thread
            levels = self.features(torch.from_numpy(image).permute(2, 0, 1)[None])
            return image, levels, prepare(levels)

    def get(self, k: int) -> tuple[np.ndarray, list[Level], list[Prepared]]:
        if k not in self._extracted:
            future = self._ahead.pop(k, None)
            self._extracted[k] = future.result() if future is not None else self._extract(k)
        return self._extracted[k]

    def prefetch(self, pool: ThreadPoolExecutor, k: int) -> None:
        """Start extracting frame k in ``pool`` (nothing past the last frame, nor twice)."""
        if k < len(self.frames) and k not in self._extracted and k not in self._ahead:
            self._ahead[k] = pool.submit(self._extract, k)

    def forget(self, keep: set[int]) -> None:
        """Drop every extracted frame but ``keep`` (anchors keep their own samples)."""
        self._extracted = {k: v for k, v in self._extracted.items() if k in keep}


class Tracker:
    """Tracks a frame set given per-frame relative inverse-depth priors and a feature extractor."""

    def __init__(self, frames: FrameSet, inv_prior: FramePrior, confidence: FramePrior, features, config: FBAConfig):
        """``inv_prior`` and ``confidence`` give frame k's ``[H, W]`` prior inverse depth and its confidence at
        ``[k]`` (arrays, or an artifact's :class:`~stages.common.artifacts.FrameReader`)."""
        self.frames, self.prior, self.conf = frames, inv_prior, confidence
        self.features, self.config = features, config
        self.K = torch.tensor(frames.intrinsics.as_array(), dtype=torch.float32)
        self.size = (frames.width, frames.height)
        self._features = FeatureCache(frames, features)
        self._uv = pixel_centres(frames.width, frames.height)
        self.exponent = 1.0  # applied to every prior; calibrated by the windowed adjustment
        self._exponent_estimates: list[float] = []
        self._scale = np.tile([1.0, 0.0], (len(frames), 1))  # alpha, beta of each frame's prior
        self._matcher = OrbMatcher()
        self._last_feature_start: tuple[tuple | None, np.ndarray | None] = (None, None)
        self._keypoints: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}

    def image(self, k: int) -> np.ndarray:
        return self._features.get(k)[0]

    def levels(self, k: int) -> list[Level]:
        return self._features.get(k)[1]

    def prepared(self, k: int) -> list[Prepared]:
        return self._features.get(k)[2]

    def shaped_prior(self, k: int) -> np.ndarray:
        """Frame k's prior raised to the current exponent (a median of 1 stays 1)."""
        return self.prior[k] if self.exponent == 1.0 else np.power(np.maximum(self.prior[k], 0.0), self.exponent)

    def anchor(self, k: int, alpha: float, beta: float) -> _Anchor | None:
        """Frame k's gradient-rich points with a confident prior, at the prior's depth brought to the map's
        scale; ``None`` with fewer than 20."""
        inv = alpha * self.shaped_prior(k) + beta
        valid = (self.conf[k] > self.config.min_confidence) & (inv > 1e-6)
        rc = select_points(self.image(k), valid, self.config.points)
        if len(rc) < 20:
            return None
        uv = self._uv[rc[:, 0], rc[:, 1]]
        depth = 1.0 / inv[rc[:, 0], rc[:, 1]]
        points = torch.tensor(backproject(uv, depth, self.frames.intrinsics), dtype=torch.float32)
        refs, confs = self._references(k, uv)
        return _Anchor(k, points, refs, confs, float(np.median(depth)), self.exponent)

    def bearing_anchor(self, k: int, median_depth: float) -> _Anchor | None:
        """Frame k's gradient-rich points as bearings, whatever their prior: enough to solve a rotation.
        ``median_depth`` (the map's) only sizes motions in pixels. ``None`` with fewer than 20 points."""
        rc = select_points(self.image(k), np.ones((self.frames.height, self.frames.width), bool), self.config.points)
        if len(rc) < 20:
            return None
        uv = self._uv[rc[:, 0], rc[:, 1]]
        points = torch.tensor(backproject(uv, np.ones(len(uv)), self.frames.intrinsics), dtype=torch.float32)
        refs, confs = self._references(k, uv)
        return _Anchor(k, points, refs, confs, median_depth, self.exponent, has_depth=False)

    def anchor_or_bearings(self, k: int, scale: np.ndarray, median_depth: float) -> _Anchor | None:
        """Frame k's depth anchor, else its bearings (its prior has too few confident points)."""
        return self.anchor(k, *scale) or self.bearing_anchor(k, median_depth)

    def _references(self, k: int, uv: np.ndarray) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Frame k's features and confidences at pixels ``uv``, per level: an anchor's reference values."""
        uvt = torch.tensor(uv, dtype=torch.float32)
        levels = self.levels(k)
        return (
            [sample(level.features[0], uvt, *self.size) for level in levels],
            [sample(level.confidence[0], uvt, *self.size)[:, 0] for level in levels],
        )

    def _align(self, anchor: _Anchor, target: int, T0: np.ndarray, lm: LMConfig) -> AlignResult:
        with torch.no_grad():
            return align(
                anchor.points,
                anchor.refs,
                anchor.confs,
                self.prepared(target),
                self.K,
                self.size,
                torch.tensor(T0, dtype=torch.float32),
                lm,
                rotation_only=not anchor.has_depth,
            )

    def _solve_pair(
        self,
        anchor: _Anchor,
        b: int,
        velocity: np.ndarray,
        lm: LMConfig,
        fine_only: LMConfig,
        accelerated: np.ndarray | None = None,
    ) -> AlignResult:
        """Align the anchor's points into frame b from several starts and keep the best pose seen.

        The constant-velocity guess is solved both coarse to fine and at the finer levels only: on a repetitive
        texture in a turn (a brick wall filling the view) the coarse level can pull a good start into a wrong
        basin, and lowers its own cost doing so. The ``accelerated`` guess (constant acceleration) is solved at
        the finer levels, unless it is within :data:`SAME_START_PX` of the velocity guess. Results and starts
        are ranked by their finest-level cost on the points all of them keep in view. The middle level can pull
        even a start that was already right away; when a start ranks first it is solved at the finest level
        alone. Unless the best converged cleanly, the identity (a stop) is tried as well, and then a start
        from ORB matches (:meth:`_feature_start`: a wide baseline, as between an orbit's keyframes).
        A bearing anchor's starts and solutions are rotations."""
        if not anchor.has_depth:
            velocity = _rotation_part(velocity)
            accelerated = None if accelerated is None else _rotation_part(accelerated)
        starts = [velocity]
        if accelerated is not None and self._pixels_apart(accelerated, velocity, anchor.median_depth) > SAME_START_PX:
            starts.append(accelerated)
        results = [self._align(anchor, b, velocity, lm)] + [self._align(anchor, b, T0, fine_only) for T0 in starts]
        poses = [r.T for r in results] + [torch.tensor(T0, dtype=torch.float32) for T0 in starts]
        costs = self._shared_costs(anchor, b, poses)
        first = int(np.argmin(costs))
        if first < len(results):
            best = results[first]
        else:
            finest_only = replace(lm, iterations=(0,) * (len(lm.iterations) - 1) + lm.iterations[-1:])
            best = self._align(anchor, b, starts[first - len(results)], finest_only)
        # A start from matches is solved at the finer levels: the coarse level can pull even a start within a
        # degree into a wrong basin in a fast turn (docs/track.md). In a fast turn it is always tried.
        fallbacks = [(lambda: np.eye(4), lm), (lambda: self._feature_start(anchor, b), fine_only)]
        if motion(velocity)[1] >= FAST_TURN_DEG:
            best = self._better(anchor, b, best, *fallbacks.pop())
        for start, levels in fallbacks:
            if self._good(best) and best.inlier_ratio > 0.5:
                break
            best = self._better(anchor, b, best, start, levels)
        return best

    def _better(
        self,
        anchor: _Anchor,
        b: int,
        best: AlignResult,
        start: Callable[[], np.ndarray | None],
        levels: LMConfig,
    ) -> AlignResult:
        """``best``, or the solve from ``start()`` (a pose, or ``None`` for no start) where that is preferred."""
        T0 = start()
        if T0 is None:
            return best
        other = self._align(anchor, b, T0, levels)
        return other if self._preferred(anchor, b, other, best) else best

    def _preferred(self, anchor: _Anchor, b: int, other: AlignResult, best: AlignResult) -> bool:
        """Whether ``other`` beats ``best``: by their finest-level costs on the points both keep in view, unless
        either keeps almost none of the anchor's points in view (a start from a wrong motion model can lose the
        scene altogether, and then shares no points to be ranked on): then the one with more inliers."""
        if min(other.inlier_ratio, best.inlier_ratio) < COMPARABLE_INLIERS:
            return other.inlier_ratio > best.inlier_ratio
        kept, cost = self._shared_costs(anchor, b, [best.T, other.T])
        return cost < kept

    def _orb(self, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        if k not in self._keypoints:
            gray = cv2.cvtColor(self.frames.read(k), cv2.COLOR_RGB2GRAY)
            self._keypoints = {j: v for j, v in self._keypoints.items() if j > k - 64}
            self._keypoints[k] = self._matcher.detect(gray)
        return self._keypoints[k]

    def _turn_confirmed(
        self,
        anchor: _Anchor,
        b: int,
        T_ab: np.ndarray,
        steps: list[tuple[float, float]],
        median_depth: float,
        stale: int,
    ) -> bool:
        """Whether a pair the jump test flagged only turned faster than the recent pairs, by a rotation that ORB
        matches confirm to within :data:`FEATURE_AGREEMENT_DEG`."""
        translation = T_ab.copy()
        translation[:3, :3] = np.eye(3)
        if anchor.has_depth and motion_jumps(translation, steps, median_depth, self.config, stale=stale):
            return False
        T0 = self._feature_start(anchor, b)
        return T0 is not None and motion(T0 @ invert_pose(_rotation_part(T_ab)))[1] <= FEATURE_AGREEMENT_DEG

    def _feature_start(self, anchor: _Anchor, b: int) -> np.ndarray | None:
        """A start for aligning the anchor into b from ORB matches: PnP (RANSAC) on the anchor's aligned prior
        where it is confident, else the rotation that the matches' homography inliers give; ``None`` without
        enough matches. The last answer is kept: a pair asks twice in a fast turn."""
        if self._last_feature_start[0] != (anchor.index, b, anchor.has_depth):
            self._last_feature_start = ((anchor.index, b, anchor.has_depth), self._match_start(anchor, b))
        return self._last_feature_start[1]

    def _match_start(self, anchor: _Anchor, b: int) -> np.ndarray | None:
        matched = self._matcher.match(self._orb(anchor.index), self._orb(b))
        if matched is None:
            return None
        p_a, p_b = matched
        K = self.frames.intrinsics.matrix()
        if anchor.has_depth:
            alpha, beta = self._scale[anchor.index]
            inv = alpha * self.shaped_prior(anchor.index) + beta
            r, c = (
                np.clip(p_a[:, 1].astype(int), 0, self.frames.height - 1),
                np.clip(p_a[:, 0].astype(int), 0, self.frames.width - 1),
            )
            usable = (self.conf[anchor.index][r, c] > self.config.min_confidence) & (inv[r, c] > 1e-6)
            if usable.sum() >= 20:
                points = backproject(p_a[usable], 1.0 / inv[r, c][usable], self.frames.intrinsics)
                Kcv = K.copy()
                Kcv[:2, 2] -= 0.5  # OpenCV: pixel centres at integers
                ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                    points,
                    p_b[usable] - 0.5,
                    Kcv,
                    None,
                    reprojectionError=2.0,
                    iterationsCount=200,
                    flags=cv2.SOLVEPNP_EPNP,
                )
                if ok and inliers is not None and len(inliers) >= 20 and np.isfinite(tvec).all():
                    kept = inliers[:, 0]
                    rvec, tvec = cv2.solvePnPRefineLM(points[kept], p_b[usable][kept] - 0.5, Kcv, None, rvec, tvec)
                    T = np.eye(4)
                    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec[:, 0]
                    return T
        keep = homography_inliers(p_a, p_b)
        if keep is None:
            return None
        T = np.eye(4)
        T[:3, :3] = best_rotation(p_a[keep], p_b[keep], K)
        return T

    def _shared_costs(self, anchor: _Anchor, b: int, poses: list[torch.Tensor]) -> np.ndarray:
        """Finest-level costs of the anchor's points in b at each pose, over the points every pose keeps in view."""
        with torch.no_grad():
            return shared_costs(
                anchor.points,
                anchor.refs[-1],
                anchor.confs[-1],
                self.prepared(b)[-1],
                self.K,
                self.size,
                poses,
                self.config.lm.cauchy,
            ).numpy()

    def _pixels_apart(self, A: np.ndarray, B: np.ndarray, depth: float) -> float:
        """About how far apart (pixels) two relative poses put a point at ``depth``: rotation plus translation."""
        moved, turned = motion(A @ invert_pose(B))
        return float(self.K[0]) * (np.radians(turned) + moved / max(depth, 1e-9))

    def _good(self, r: AlignResult) -> bool:
        return r.cost <= r.initial_cost and r.inlier_ratio >= self.config.min_inliers

    def _local_map(self, anchors: list[_Anchor], c2w: np.ndarray, a: int) -> _Anchor:
        """The anchors' points, expressed in frame a's camera, as one anchor: aligning it into b constrains
        b's pose by several baselines and several depth priors at once."""
        to_a = invert_pose(c2w[a])
        points = torch.cat(
            [
                torch.tensor(transform_points(to_a @ c2w[x.index], x.points.double().numpy()), dtype=torch.float32)
                for x in anchors
            ]
        )
        return _Anchor(
            a,
            points,
            [torch.cat(level) for level in zip(*(x.refs for x in anchors))],
            [torch.cat(level) for level in zip(*(x.confs for x in anchors))],
            float(points[:, 2].median()),
        )

    def run(self) -> TrackResult:
        """Track every frame. The solver's tensors are small (hundreds of points), so torch runs single-threaded
        here, and a worker thread extracts the next frame's features meanwhile: a 300-frame corridor took 46 s
        with two intra-op threads, 40 s with one, 35 s with the features extracted ahead (2 cores)."""
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with ThreadPoolExecutor(1) as pool:
                return self._run(pool)
        finally:
            torch.set_num_threads(threads)

    def _run(self, pool: ThreadPoolExecutor) -> TrackResult:
        n, cfg = len(self.frames), self.config
        r = TrackResult.start(n, self._scale)
        self._features.prefetch(pool, 1)
        prev = self.anchor_or_bearings(0, r.depth_scale[0], 1.0)
        keys: list[_Anchor] = [prev] if prev is not None and prev.has_depth else []
        r.keyframe[0] = bool(keys)
        r.state[0] = LOST if prev is None else TRACKED  # frame 0 defines the world frame
        steps: list[tuple[float, float]] = []  # recent good motions: translation, rotation (degrees)
        last_step = 0  # the frame of the latest of them
        window: list[tuple[_Anchor, WindowFrame]] = []
        if keys and cfg.window.keyframes:
            window = self._adjust(window, prev, 0, r.c2w)
        lm = cfg.lm
        fine_only = replace(lm, iterations=(0,) + tuple(lm.iterations[1:]))
        median_depth = prev.median_depth if keys else 1.0  # the map's, in scene units
        for b in progress.track(range(1, n), "tracking (FBA)", total=n - 1):
            a = b - 1
            self._features.prefetch(pool, b + 1)
            velocity = r.relative[a]
            guess = velocity if r.state[a] == TRACKED else _decayed(velocity)
            located = None  # (depth anchor, its pose to b) when b was tracked with depth
            best = None
            if prev is not None:
                # Constant acceleration: the velocity changed once more by its last change (two good pairs needed).
                accelerated = (
                    velocity @ velocity @ invert_pose(r.relative[a - 1])
                    if a >= 2 and r.state[a] == r.state[a - 1] == TRACKED
                    else None
                )
                best = self._solve_pair(prev, b, guess, lm, fine_only, accelerated)
                T_ab = _as_pose(best.T)
                stale = b - last_step
                ok = self._good(best) and (
                    not motion_jumps(T_ab, steps, median_depth, cfg, not prev.has_depth, stale)
                    or self._turn_confirmed(prev, b, T_ab, steps, median_depth, stale)
                )
                if ok and prev.has_depth:
                    T_ab = self._refine_on_map(prev, keys, r.c2w, b, T_ab, best, steps, fine_only, stale)
                    located = (prev, T_ab)
                elif ok:
                    # Only the rotation is known: the translation keeps the motion model's, fading.
                    T_ab[:3, 3] = guess[:3, 3]
                    located = self._locate_on_keyframe(keys, r.c2w, a, b, T_ab, steps, median_depth, fine_only)
            if located is None and (best is None or not ok):
                located = self._relocalise(keys, r.c2w, a, b, guess, lm, fine_only)
                ok = located is not None
                T_ab = guess
            if located is not None:
                key, T_kb = located
                r.c2w[b] = orthonormalize(r.c2w[key.index] @ invert_pose(T_kb))
                r.state[b] = TRACKED
            else:
                r.c2w[b] = orthonormalize(r.c2w[a] @ invert_pose(T_ab))
                r.state[b] = ROTATION_ONLY if ok else LOST
            r.relative[b] = orthonormalize(invert_pose(r.c2w[b]) @ r.c2w[a])
            r.converged[b] = r.state[b] != LOST
            if best is not None:
                r.cost[b], r.iterations[b], r.inlier_ratio[b] = best.cost, best.iterations, best.inlier_ratio
            if r.state[b] == TRACKED and prev is not None and prev.has_depth:
                steps.append(motion(r.relative[b]))
                last_step = b
            # b's prior to the map's scale, from the depth anchor that located b, else from the last keyframe.
            if located is not None and located[0] is prev:
                reference = (prev, r.relative[b])
            elif located is not None or not keys:
                reference = located
            else:
                reference = (keys[-1], invert_pose(r.c2w[b]) @ r.c2w[keys[-1].index])
            if reference is not None:
                (r.depth_scale[b], r.prior_slope[b]) = self._fit_scale(reference[0], reference[1], b, r.depth_scale[a])
            else:
                r.depth_scale[b] = r.depth_scale[a]
            r.depth_exponent[b] = self.exponent
            gated = (
                r.state[b] == TRACKED and located[0] is prev and cfg.shape_gate and r.prior_slope[b] < cfg.shape_gate
            )
            moved_on = self._carried(prev, r.relative[b], b) if gated else None
            r.prior_carried[b] = moved_on is not None
            prev = moved_on if moved_on is not None else self.anchor_or_bearings(b, r.depth_scale[b], median_depth)
            if (
                prev is not None
                and prev.has_depth
                and r.state[b] == TRACKED
                and (not keys or self._new_keyframe(keys[-1], r.c2w[keys[-1].index], r.c2w[b]))
            ):
                keys.append(prev)
                r.keyframe[b] = True
                median_depth = prev.median_depth
                keys = keys[-max(cfg.map_keyframes, 1, RELOCALISE_KEYFRAMES) :]
                if cfg.window.keyframes:
                    window = self._adjust(window, prev, b, r.c2w)
                    first = max(window[0][1].index, 1)  # frames before the window did not move
                    r.relative[first : b + 1] = np.linalg.inv(r.c2w[first : b + 1]) @ r.c2w[first - 1 : b]
            self._features.forget({b})  # anchors keep their own samples; only b's maps are needed next
        return r

    def _refine_on_map(
        self,
        prev: _Anchor,
        keys: list[_Anchor],
        c2w: np.ndarray,
        b: int,
        T_ab: np.ndarray,
        best: AlignResult,
        steps: list[tuple[float, float]],
        fine_only: LMConfig,
        stale: int,
    ) -> np.ndarray:
        """The pair's pose refined against the local map (a's points and the recent keyframes', at the two finer
        levels), where that converges with at least 80 % of the pair's inlier share (``steps`` and ``stale`` as
        for :func:`motion_jumps`)."""
        cfg = self.config
        others = [k for k in keys[-cfg.map_keyframes :] if k.index != prev.index] if cfg.map_keyframes else []
        if not others:
            return T_ab
        refined = self._align(self._local_map([prev] + others, c2w, prev.index), b, T_ab, fine_only)
        T_ref = _as_pose(refined.T)
        if (
            self._good(refined)
            and refined.inlier_ratio >= 0.8 * best.inlier_ratio
            and not motion_jumps(T_ref, steps, prev.median_depth, cfg, stale=stale)
        ):
            return T_ref
        return T_ab

    def _locate_on_keyframe(
        self,
        keys: list[_Anchor],
        c2w: np.ndarray,
        a: int,
        b: int,
        T_ab: np.ndarray,
        steps: list[tuple[float, float]],
        median_depth: float,
        fine_only: LMConfig,
    ) -> tuple[_Anchor, np.ndarray] | None:
        """A frame posed by its rotation alone, tracked with depth against the newest keyframe that it sees
        (its translation then comes from the keyframe's points); ``None`` where that does not converge."""
        if not keys:
            return None
        key = keys[-1]
        T_kb = T_ab @ invert_pose(c2w[a]) @ c2w[key.index]
        if self._project(key, T_kb)[2].mean() < 0.3:
            return None
        found = self._align(key, b, T_kb, fine_only)
        T = _as_pose(found.T)
        if (
            self._good(found)
            and found.inlier_ratio >= self.config.min_inliers
            and not self._jumped_from(T, T_kb, median_depth)
        ):
            return key, T
        return None

    def _relocalise(
        self,
        keys: list[_Anchor],
        c2w: np.ndarray,
        a: int,
        b: int,
        guess: np.ndarray,
        lm: LMConfig,
        fine_only: LMConfig,
    ) -> tuple[_Anchor, np.ndarray] | None:
        """After a failed pair: the recent keyframes, newest first, aligned into b from the motion model's pose
        and from ORB matches (at the finer levels, as in :meth:`_solve_pair`); the first that converges locates
        b."""
        predicted = invert_pose(c2w[a] @ invert_pose(guess))  # b's world-to-camera
        for key in reversed(keys[-RELOCALISE_KEYFRAMES:]):
            from_model = predicted @ c2w[key.index]
            for T0 in (from_model, self._feature_start(key, b)):
                if T0 is None:
                    continue
                found = self._align(key, b, T0, lm if T0 is from_model else fine_only)
                if not (self._good(found) and found.inlier_ratio >= 0.5):
                    continue
                T = _as_pose(found.T)
                # A solve that slid far from the motion model has followed a cost with nothing to hold it (a
                # blank wall fits any pose); a far pose needs the matches' evidence, the second start.
                if T0 is from_model and self._jumped_from(T, T0, key.median_depth):
                    continue
                return key, T
        return None

    def _jumped_from(self, T: np.ndarray, start: np.ndarray, median_depth: float) -> bool:
        """Whether a solve moved far from its start: more than a frame's rotation margin, or a tenth of the depth."""
        moved, turned = motion(T @ invert_pose(start))
        return turned > self.config.jump_rotation_deg or moved > 0.1 * median_depth

    def _adjust(
        self, window: list[tuple[_Anchor, WindowFrame]], anchor: _Anchor, b: int, c2w: np.ndarray
    ) -> list[tuple[_Anchor, WindowFrame]]:
        """Add keyframe b to the window and bundle-adjust it. Each adjusted keyframe moves by its correction and
        its anchor takes the adjusted depths; each frame between two keyframes moves by a blend of their
        corrections, by its place between them. The window's shape exponent updates the prior's exponent (the
        median of all windows' estimates: a fast turn's window can be far off)."""
        cfg = self.config.window
        z = anchor.points[:, 2]
        frame = WindowFrame(
            b,
            invert_pose(c2w[b]),
            anchor.points / z[:, None],
            -torch.log(z),
            anchor.refs,
            anchor.confs,
            self.prepared(b),
        )
        window = (window + [(anchor, frame)])[-cfg.keyframes :]
        frames = [f for _, f in window]
        before = [invert_pose(f.w2c) for f in frames]
        if len(frames) <= cfg.fixed:
            return window
        stepped, gamma = bundle_adjust(frames, self.K, self.size, cfg, [a.median_depth for a, _ in window])
        if not stepped:
            return window
        self._exponent_estimates.append(anchor.exponent * gamma)
        self.exponent = float(np.clip(np.median(self._exponent_estimates), 0.5, 2.0))
        corrections = [invert_pose(f.w2c) @ invert_pose(old) for f, old in zip(frames, before)]
        for i in range(len(frames) - 1):
            start, end = frames[i].index, frames[i + 1].index
            for j in range(start + 1, end):
                share = (j - start) / (end - start)
                c2w[j] = blend_poses(corrections[i] @ c2w[j], corrections[i + 1] @ c2w[j], share)
        for (a, f), correction in zip(window, corrections):
            c2w[f.index] = correction @ c2w[f.index]
            a.points = f.rays * torch.exp(-f.eta)[:, None]
            a.median_depth = float(a.points[:, 2].median())
        return window

    def _project(self, anchor: _Anchor, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The anchor's points moved by ``T``: pixels, z-depth, and whether each lands in front, in the image."""
        uv, z = project(transform_points(T, anchor.points.double().numpy()), self.frames.intrinsics)
        with np.errstate(invalid="ignore"):
            inside = (
                (z > 1e-6)
                & (uv[:, 0] >= 0)
                & (uv[:, 0] < self.frames.width)
                & (uv[:, 1] >= 0)
                & (uv[:, 1] < self.frames.height)
            )
        return uv, z, inside

    def _carried(self, anchor: _Anchor, T_ab: np.ndarray, b: int) -> _Anchor | None:
        """The anchor's points that land in b, moved into b's camera, with b's features at their projections;
        ``None`` when fewer than half of ``points`` land there (b's own prior is then used)."""
        uv, z, inside = self._project(anchor, T_ab)
        if inside.sum() < self.config.points // 2:
            return None
        points = torch.tensor(transform_points(T_ab, anchor.points.double().numpy()[inside]), dtype=torch.float32)
        refs, confs = self._references(b, uv[inside])
        return _Anchor(b, points, refs, confs, float(points[:, 2].median()), anchor.exponent)

    def _fit_scale(self, anchor: _Anchor, T_ab: np.ndarray, b: int, fallback: np.ndarray) -> tuple[np.ndarray, float]:
        """Fit ``1 / z_predicted = alpha * prior_b ** exponent + beta`` on a's confident points seen in b.

        Also returns the shape test: the robust slope of the log of b's aligned prior against the log of the
        predicted inverse depths (1 for a prior of the map's shape; 1 when there are too few points to tell).
        """
        uv, z, inside = self._project(anchor, T_ab)
        if inside.sum() < 20:
            return fallback, 1.0
        r, c = uv[inside, 1].astype(int), uv[inside, 0].astype(int)
        x = self.shaped_prior(b)[r, c].astype(np.float64)
        y = 1.0 / z[inside]
        confidence = self.conf[b][r, c]
        good = confidence > self.config.scale_confidence
        if good.sum() < 20:
            # A frame turning onto new structure can have little confident prior where the map lands. The
            # fallback (a's scale) holds only for a prior of a's median depth, so fit on the usable points first.
            good = confidence > self.config.min_confidence
        if good.sum() < 20:
            return fallback, 1.0
        x, y = x[good], y[good]
        # Huber IRLS: scale (and, for affine-invariant network priors, shift), from the median ratio.
        shift = self.config.fit_shift
        A = np.stack([x, np.ones_like(x)] if shift else [x], 1)
        start = np.array([float(np.median(y / np.maximum(x, 1e-9)))] + ([0.0] if shift else []))
        solution = _huber_lstsq(A, y, start)
        alpha, beta = float(solution[0]), float(solution[1]) if shift else 0.0
        if alpha <= 0 or not np.isfinite(alpha):
            return fallback, 1.0
        aligned = alpha * x + beta
        positive = aligned > 1e-9
        if positive.sum() < 20:
            return fallback, 1.0
        return np.array([alpha, beta]), _robust_slope(np.log(y[positive]), np.log(aligned[positive]))

    def _new_keyframe(self, key: _Anchor, c2w_key: np.ndarray, c2w_b: np.ndarray) -> bool:
        cfg = self.config
        T = invert_pose(c2w_b) @ c2w_key
        inside = self._project(key, T)[2].mean()
        moved, rotation = motion(T)
        baseline = moved / max(key.median_depth, 1e-9)
        return inside < cfg.keyframe_overlap or baseline > cfg.keyframe_baseline or rotation > cfg.keyframe_rotation_deg
