"""Sequential FBA tracking: frame-to-frame alignment refined against a local map, with depth-scale consistency.

For each new frame b (previous frame a, last keyframe k):

1. Points of a (gradient-rich, with a confident aligned depth) are aligned into b from the constant-velocity
   guess, twice: coarse to fine, and at the two finer levels only (the coarse level can pull a good start into
   a wrong basin, as on a brick wall in a turn). A turn that speeds up leaves the velocity guess a degree or
   more behind, outside the fine levels' basin on such a texture, so the velocity changed once more by its last
   change (constant acceleration) is solved at the finer levels too. Unless the best converged cleanly, the
   identity is tried as well. Solved poses and starts are ranked by their finest-level cost on the points
   all of them keep in view; a start that ranks first is solved at the finest level alone.
2. The pose is refined at the two finer levels against a local map: a's points and the last
   ``map_keyframes`` keyframes' points, moved into a's camera by their tracked poses, in one solve. The
   keyframes add longer baselines and other frames' depth priors, which cuts drift; the refinement is kept
   when it converges with at least 80 % of the pair's inlier share.
3. b's depth prior is brought to the trajectory's scale: a robust fit ``inv = alpha * prior + beta`` against
   the inverse depths that a's points predict in b (the shift only for affine-invariant network priors,
   ``fit_shift``). Only a's points: the keyframes' points, seen from farther, carry the prior's depth-dependent
   error into the fit and made the scale drift faster in the benchmark.
   Shape gate: a wrong two-view pose in the depth stage (in fast turns) leaves a confident prior of the wrong
   shape, flattened or even inverted, and a scale fitted to it makes the trajectory's scale jump. So the fit
   also measures the robust slope of log(aligned prior) against log(predicted inverse depth); when it is
   below ``shape_gate`` (1 for a prior of the map's shape) and the pair converged, b does not use its prior:
   it carries a's points on, moved by the tracked pose, with b's features at their projections
   (``prior_carried``). Only low slopes: a steep one came, in the benchmark, from a wrong pose, with b's
   prior right. Only converged pairs, for the same reason: a wrong pose makes a right prior look wrong.
4. At each new keyframe, a windowed bundle adjustment (:mod:`.window`) refines the last ``window.keyframes``
   keyframes' poses, depth scales and the prior's shape jointly, the oldest ``window.fixed`` poses held
   fixed. Each adjusted keyframe's points keep the adjusted depths, and the frames tracked between two
   keyframes take a blend of the two keyframes' corrections, by where they lie between them: moved rigidly
   with the earlier keyframe, they left a step of up to 1.5x the others into the next one, and the velocity
   guess after it inherited that step. Each window's shape exponent, times the exponent the newest
   keyframe's prior was raised to, estimates the prior's depth compression: every later frame's prior is
   raised to the median of those estimates (``inv = alpha * prior ** exponent + beta``), so the scale fit no
   longer inherits the compression.
5. Failure detection: a pair whose cost did not drop, whose inlier share is below ``min_inliers``, or whose
   translation or rotation jumps beyond ``jump_factor`` times the recent median (plus a margin) is flagged
   ``converged = False``; its pose then falls back to constant velocity.

Keyframe rule: b becomes a keyframe when fewer than ``keyframe_overlap`` of the last keyframe's points still
project into b, or the baseline exceeds ``keyframe_baseline`` x the keyframe's median depth, or the rotation
exceeds ``keyframe_rotation_deg``.
"""

from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..common import progress
from ..common.frames import FrameSet
from ..common.geometry import backproject, blend_poses, invert_pose, motion, orthonormalize, pixel_centres, project, transform_points
from .fba import AlignResult, LMConfig, Prepared, align, prepare, sample, select_points, shared_costs
from .features import Level
from .window import WindowConfig, WindowFrame, bundle_adjust

log = logging.getLogger("dpsr")

SAME_START_PX = 0.5  # starts closer than this (pixels) end in the same minimum at the finest level


@dataclass
class FBAConfig:
    """Options of the FBA tracker (see the module docstring).

    Attributes:
        points: alignment points per frame.
        lm: the solver's options.
        min_confidence: prior confidence a point needs.
        fit_shift: fit an inverse-depth shift as well as a scale (set for affine-invariant network priors).
        scale_confidence: prior confidence in b that a point needs to enter the scale fit (``min_confidence``
            where fewer than 20 points have it).
        shape_gate: a frame whose prior's log-log slope against the predicted inverse depths is below this
            carries the previous frame's points on instead of its prior's (0: off).
        min_inliers: inlier share below which a pair is flagged.
        jump_factor: a motion beyond this many times the recent median is flagged.
        jump_rotation_deg: margin added to the rotation jump test, degrees.
        map_keyframes: keyframes whose points join a's in the local-map refinement (0: a's points only).
        keyframe_overlap, keyframe_baseline, keyframe_rotation_deg: the keyframe rule.
        window: the windowed bundle adjustment run at each new keyframe (it also calibrates the prior's exponent).
    """

    points: int = 400
    lm: LMConfig = field(default_factory=LMConfig)
    min_confidence: float = 0.3
    fit_shift: bool = False
    scale_confidence: float = 0.6
    shape_gate: float = 0.6
    min_inliers: float = 0.3
    jump_factor: float = 3.0
    jump_rotation_deg: float = 3.0
    map_keyframes: int = 1
    keyframe_overlap: float = 0.6
    keyframe_baseline: float = 0.15
    keyframe_rotation_deg: float = 10.0
    window: WindowConfig = field(default_factory=WindowConfig)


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


def _as_pose(T: torch.Tensor) -> np.ndarray:
    """A float32 solver pose as a rigid float64 transform."""
    return orthonormalize(T.double().numpy())


def motion_jumps(T_ab: np.ndarray, recent: list[tuple[float, float]], median_depth: float, config: FBAConfig) -> bool:
    """Whether a pair's motion (translation, or rotation in degrees) jumps far beyond the median of the
    ``recent`` good pairs' motions; the margins keep a start from rest from being flagged."""
    if not recent:
        return False
    step, turn = np.median(np.array(recent[-5:]), axis=0)
    moved, turned = motion(T_ab)
    return moved > config.jump_factor * step + 0.02 * median_depth or turned > config.jump_factor * turn + config.jump_rotation_deg


@dataclass
class _Anchor:
    """A frame's points, ready to be aligned into another frame."""

    index: int
    points: torch.Tensor
    refs: list[torch.Tensor]
    confs: list[torch.Tensor]
    median_depth: float
    exponent: float = 1.0  # the exponent of the prior the points were back-projected with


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


class Tracker:
    """Tracks a frame set given per-frame relative inverse-depth priors and a feature extractor."""

    def __init__(self, frames: FrameSet, inv_prior: np.ndarray, confidence: np.ndarray, features, config: FBAConfig):
        self.frames, self.prior, self.conf = frames, inv_prior, confidence
        self.features, self.config = features, config
        self.K = torch.tensor(frames.intrinsics.as_array(), dtype=torch.float32)
        self.size = (frames.width, frames.height)
        self._extracted: dict[int, tuple[np.ndarray, list[Level], list[Prepared]]] = {}  # image, levels, maps
        self._ahead: dict[int, Future] = {}  # frames whose features a worker thread is extracting
        self._uv = pixel_centres(frames.width, frames.height)
        self.exponent = 1.0  # applied to every prior; calibrated by the windowed adjustment
        self._exponent_estimates: list[float] = []

    def _extract(self, k: int) -> tuple[np.ndarray, list[Level], list[Prepared]]:
        """Frame k's image, feature levels and prepared maps (pure: safe in the worker thread)."""
        image = self.frames.read_float(k)
        with torch.no_grad():  # grad mode is per thread
            levels = self.features(torch.from_numpy(image).permute(2, 0, 1)[None])
            return image, levels, prepare(levels)

    def _get(self, k: int) -> tuple[np.ndarray, list[Level], list[Prepared]]:
        if k not in self._extracted:
            future = self._ahead.pop(k, None)
            self._extracted[k] = future.result() if future is not None else self._extract(k)
        return self._extracted[k]

    def _extract_ahead(self, pool: ThreadPoolExecutor, k: int) -> None:
        if k < len(self.frames) and k not in self._extracted and k not in self._ahead:
            self._ahead[k] = pool.submit(self._extract, k)

    def image(self, k: int) -> np.ndarray:
        return self._get(k)[0]

    def levels(self, k: int) -> list[Level]:
        return self._get(k)[1]

    def prepared(self, k: int) -> list[Prepared]:
        return self._get(k)[2]

    def _forget(self, keep: set[int]) -> None:
        self._extracted = {k: v for k, v in self._extracted.items() if k in keep}

    def shaped_prior(self, k: int) -> np.ndarray:
        """Frame k's prior raised to the current exponent (a median of 1 stays 1)."""
        return self.prior[k] if self.exponent == 1.0 else np.power(np.maximum(self.prior[k], 0.0), self.exponent)

    def anchor(self, k: int, alpha: float, beta: float) -> _Anchor | None:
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

    def _references(self, k: int, uv: np.ndarray) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Frame k's features and confidences at pixels ``uv``, per level: an anchor's reference values."""
        uvt = torch.tensor(uv, dtype=torch.float32)
        levels = self.levels(k)
        return ([sample(l.features[0], uvt, *self.size) for l in levels],
                [sample(l.confidence[0], uvt, *self.size)[:, 0] for l in levels])

    def _align(self, anchor: _Anchor, target: int, T0: np.ndarray, lm: LMConfig) -> AlignResult:
        with torch.no_grad():
            return align(anchor.points, anchor.refs, anchor.confs, self.prepared(target), self.K, self.size,
                         torch.tensor(T0, dtype=torch.float32), lm)

    def _solve_pair(self, anchor: _Anchor, b: int, velocity: np.ndarray, lm: LMConfig, fine_only: LMConfig,
                    accelerated: np.ndarray | None = None) -> AlignResult:
        """Align the anchor's points into frame b from several starts and keep the best pose seen.

        The constant-velocity guess is solved both coarse to fine and at the finer levels only: on a repetitive
        texture in a turn (a brick wall filling the view) the coarse level can pull a good start into a wrong
        basin, and lowers its own cost doing so. The ``accelerated`` guess (constant acceleration) is solved at
        the finer levels, unless it is within :data:`SAME_START_PX` of the velocity guess. Results and starts
        are ranked by their finest-level cost on the points all of them keep in view. The middle level can pull
        even a start that was already right away; when a start ranks first it is solved at the finest level
        alone. Unless the best converged cleanly, the identity (a stop) is tried as well."""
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
        if not (self._good(best) and best.inlier_ratio > 0.5):
            stopped = self._align(anchor, b, np.eye(4), lm)
            kept, stop = self._shared_costs(anchor, b, [best.T, stopped.T])
            best = stopped if stop < kept else best
        return best

    def _shared_costs(self, anchor: _Anchor, b: int, poses: list[torch.Tensor]) -> np.ndarray:
        """Finest-level costs of the anchor's points in b at each pose, over the points every pose keeps in view."""
        with torch.no_grad():
            return shared_costs(anchor.points, anchor.refs[-1], anchor.confs[-1], self.prepared(b)[-1], self.K, self.size,
                                poses, self.config.lm.cauchy).numpy()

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
        points = torch.cat([torch.tensor(transform_points(to_a @ c2w[x.index], x.points.double().numpy()), dtype=torch.float32) for x in anchors])
        return _Anchor(
            a, points,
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
        c2w = np.tile(np.eye(4), (n, 1, 1))
        relative = np.tile(np.eye(4), (n, 1, 1))
        converged = np.ones(n, bool)
        cost, iters, inliers = np.zeros(n), np.zeros(n, np.int64), np.ones(n)
        scale = np.tile([1.0, 0.0], (n, 1))
        exponent = np.ones(n)
        slope, carried = np.ones(n), np.zeros(n, bool)
        keyframe = np.zeros(n, bool)
        keyframe[0] = True
        self._extract_ahead(pool, 1)
        prev = self.anchor(0, *scale[0])
        keys: list[_Anchor] = [prev] if prev is not None else []
        steps: list[tuple[float, float]] = []  # recent good motions: translation, rotation (degrees)
        window: list[tuple[_Anchor, WindowFrame]] = []
        if prev is not None and cfg.window.keyframes:
            window = self._adjust(window, prev, 0, c2w)
        lm = cfg.lm
        fine_only = replace(lm, iterations=(0,) + tuple(lm.iterations[1:]))
        for b in progress.track(range(1, n), "tracking (FBA)", total=n - 1):
            a = b - 1
            self._extract_ahead(pool, b + 1)
            velocity = relative[a]
            if prev is None:  # no usable points in a: keep moving as before
                relative[b], converged[b] = velocity, False
                c2w[b] = orthonormalize(c2w[a] @ invert_pose(relative[b]))
                prev = self.anchor(b, *scale[a])
                continue
            # Constant acceleration: the velocity changed once more by its last change (two good pairs needed).
            accelerated = velocity @ velocity @ invert_pose(relative[a - 1]) if a >= 2 and converged[a] and converged[a - 1] else None
            best = self._solve_pair(prev, b, velocity, lm, fine_only, accelerated)
            T_ab = _as_pose(best.T)
            ok = self._good(best) and not motion_jumps(T_ab, steps, prev.median_depth, cfg)
            if not ok:
                T_ab = velocity  # a flagged pair falls back to constant velocity
            # Refine against the local map: a's points and the recent keyframes', at the two finer levels.
            others = [k for k in keys[-cfg.map_keyframes:] if k.index != a] if cfg.map_keyframes else []
            if ok and others:
                refined = self._align(self._local_map([prev] + others, c2w, a), b, T_ab, fine_only)
                T_ref = _as_pose(refined.T)
                if self._good(refined) and refined.inlier_ratio >= 0.8 * best.inlier_ratio and not motion_jumps(T_ref, steps, prev.median_depth, cfg):
                    T_ab = T_ref
            c2w[b] = orthonormalize(c2w[a] @ invert_pose(T_ab))
            relative[b] = orthonormalize(invert_pose(c2w[b]) @ c2w[a])
            converged[b], cost[b], iters[b], inliers[b] = ok, best.cost, best.iterations, best.inlier_ratio
            if ok:
                steps.append(motion(relative[b]))
            (scale[b], slope[b]), exponent[b] = self._fit_scale(prev, relative[b], b, scale[a]), self.exponent
            moved_on = self._carried(prev, relative[b], b) if ok and cfg.shape_gate and slope[b] < cfg.shape_gate else None
            carried[b] = moved_on is not None
            prev = moved_on if moved_on is not None else self.anchor(b, *scale[b])
            if prev is not None and (not keys or self._new_keyframe(keys[-1], c2w[keys[-1].index], c2w[b])):
                keys.append(prev)
                keyframe[b] = True
                keys = keys[-max(cfg.map_keyframes, 1):]
                if cfg.window.keyframes:
                    window = self._adjust(window, prev, b, c2w)
                    first = max(window[0][1].index, 1)  # frames before the window did not move
                    relative[first:b + 1] = np.linalg.inv(c2w[first:b + 1]) @ c2w[first - 1:b]
            self._forget({b})  # anchors keep their own samples; only b's maps are needed next
        return TrackResult(c2w, relative, converged, cost, iters, inliers, scale, exponent, slope, carried, keyframe)

    def _adjust(self, window: list[tuple[_Anchor, WindowFrame]], anchor: _Anchor, b: int, c2w: np.ndarray) -> list[tuple[_Anchor, WindowFrame]]:
        """Add keyframe b to the window and bundle-adjust it. Each adjusted keyframe moves by its correction and
        its anchor takes the adjusted depths; each frame between two keyframes moves by a blend of their
        corrections, by its place between them. The window's shape exponent updates the prior's exponent (the
        median of all windows' estimates: a fast turn's window can be far off)."""
        cfg = self.config.window
        z = anchor.points[:, 2]
        frame = WindowFrame(b, invert_pose(c2w[b]), anchor.points / z[:, None], -torch.log(z), anchor.refs, anchor.confs, self.prepared(b))
        window = (window + [(anchor, frame)])[-cfg.keyframes:]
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
            inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < self.frames.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.frames.height)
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
