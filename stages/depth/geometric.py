"""A weight-free multi-view depth prior: DIS flow, two-view geometry and triangulation.

For each frame:

1. try neighbours up to ``max_offset`` frames away on each side; for each, compute DIS optical flow both
   ways (pre-warped by the rotation's homography in a fast turn), keep forward-backward consistent pixels,
   and estimate the relative pose from the essential matrix (USAC_ACCURATE, known intrinsics);
2. skip a neighbour when a rotation alone (fitted to the flow's bearings) explains most of the flow, or when the
   flow left after removing the pose's rotation (the parallax) is too small; when the near neighbours are
   mostly rotations (a camera turning in place), search farther frames (``search_offsets``, nearest first,
   both sides) until ``min_views`` of them have parallax: a hand-held camera that turns about a point off its
   centre gathers a baseline over a second or two;
3. triangulate every consistent, textured pixel in closed form along its ray, rejecting pixels far from their
   epipolar line or behind either camera;
4. let the views vote for a reference (a pair with a wrong pose disagrees with the others), bring every
   agreeing view's unit-baseline depths to the reference's scale, drop per-pixel outliers against the views'
   median, and fuse the rest in inverse depth weighted by each view's parallax;
5. optionally (``pose_rounds``) refine: re-estimate each neighbour's pose by PnP against the fused depth,
   re-triangulate and fuse again, a few rounds (multi-view consistent poses; benchmarks/depth.py);
6. fill holes by push-pull interpolation (at low confidence), and normalise the frame so that its median
   inverse depth is 1.

The scale is arbitrary but consistent within a frame. A frame without any neighbour of enough parallax is
flagged ``low_parallax`` and is never given a triangulation of noise: it takes the depth of a recent earlier
frame that measured its own (:meth:`GeometricDepth.propagated`: carried along the flow between the two, at a
lower confidence; the stage picks the source), or, with none in reach, a flat inverse depth with zero
confidence. Each frame records the
farthest neighbour its depth came from (``offset``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..common.camera import project
from ..common.flow import DenseFlow, forward_backward_error, normalised_rays, triangulate_along_rays
from ..common.frames import FrameSet
from ..common.geometry import pixel_centres, vector_norm
from ..common.matching import OrbMatcher, best_rotation, homography_inliers, pose_from_essential

GOOD_PARALLAX_PX = 4.0  # parallax beyond which more does not help a neighbour's score
MIN_SUPPORT = 0.5  # a view must agree with the reference on this share of their common pixels
ROTATION_EXPLAINS_PX = 1.5  # a pair is a pure rotation when a rotation alone moves most pixels this close
AGREEMENT = 0.2  # relative inverse-depth difference beyond which a view's pixel is an outlier
PREWARP_PX = 4.0  # a pair whose rotation alone moves pixels this far (median) gets its flow pre-warped
FLOW_CACHE = 128  # flows kept for a later frame of their pair (a far search computes many)
PROPAGATED_CONFIDENCE = 0.5  # a carried depth's confidence is its source's times this


@dataclass
class GeometricConfig:
    """Options of the geometric prior.

    Attributes:
        max_offset: farthest neighbour tried on each side, in frames.
        search_offsets: farther offsets tried, nearest first, when the near neighbours are mostly rotations
            (empty: no search).
        min_views: the search stops once this many views have parallax.
        search_parallax_px: median rotation-free flow a searched neighbour needs, pixels (a far neighbour has
            turned farther, and its two-view rotation, with it the parallax it leaves, is less certain).
        min_parallax_px: median rotation-free flow a neighbour needs, pixels.
        noise_parallax_ratio: where no searched neighbour reaches ``search_parallax_px`` (a narrow lens moving
            forward sees little parallax near the focus of expansion), views whose parallax is at least this many
            times their flow noise (median forward-backward error) are used instead of no depth.
        fb_threshold_px: forward-backward flow disagreement above which a pixel is dropped, pixels.
        epipolar_threshold_px: distance from the epipolar line above which a pixel is dropped, pixels.
        pose_threshold_px: inlier threshold of the essential-matrix fit (OpenCV's USAC_ACCURATE), pixels.
        flow_preset: DIS preset, ``ultrafast``, ``fast`` or ``medium``.
        flow_min_side: frames whose longer side is shorter are enlarged (by a whole factor) to reach it before
            computing flow, for sub-pixel precision on small frames.
        min_texture: structure-tensor eigenvalue (of [0, 1] intensities, Sobel 3x3) that earns full confidence.
        pose_rounds: rounds of multi-view refinement (each neighbour's pose by PnP against the fused depth, then
            re-triangulation and fusion); 0 keeps the two-view poses.
        propagate: a frame with no parallax takes the depth of one of the latest earlier frames (at most the
            farthest ``search_offsets`` away) that measured their own, the one whose carried depth is the most
            confident; off leaves it flat with zero confidence.
    """

    max_offset: int = 3
    search_offsets: tuple[int, ...] = (5, 8, 12, 18, 27, 40)
    min_views: int = 2
    search_parallax_px: float = 6.0
    min_parallax_px: float = 1.0
    noise_parallax_ratio: float = 20.0
    fb_threshold_px: float = 1.0
    epipolar_threshold_px: float = 1.5
    pose_threshold_px: float = 0.5
    flow_preset: str = "medium"
    flow_min_side: int = 320
    min_texture: float = 0.002
    pose_rounds: int = 0
    propagate: bool = True


@dataclass
class TwoView:
    """Depth of frame ``i`` triangulated against one neighbour, at unit baseline."""

    depth: np.ndarray  # [H, W] z-depth, 0 where invalid
    confidence: np.ndarray  # [H, W] in [0, 1]
    parallax_px: float
    flow_noise_px: float  # median forward-backward error of the pair's flow
    R: np.ndarray  # [3, 3] with t [3] (unit length) maps frame i points to the neighbour's camera
    t: np.ndarray
    target: np.ndarray  # [H, W, 2] flow targets in the neighbour


def _agreement(a: TwoView, b: TwoView, both: np.ndarray) -> float:
    """Share of jointly valid pixels whose depths agree within :data:`AGREEMENT` after one median scale."""
    ratio = a.depth[both] / b.depth[both]
    return float((np.abs(ratio / np.median(ratio) - 1.0) < AGREEMENT).mean())


def _fuse(inv_views: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted mean of the views' inverse depths, after one round of outlier rejection against their median.

    The median, not a weighted mean, is the reference: a view with a wrong pose also overstates its parallax,
    and so its weight, and would otherwise pull the reference to itself and reject the views that are right.

    Returns the fused inverse depth, the kept views' total weight and which view pixels were kept."""
    first = np.nan_to_num(nanmedian_first_axis(np.where(weights > 0, inv_views, np.nan)))
    keep = np.abs(inv_views - first) < AGREEMENT * np.maximum(first, 1e-6)
    total = (weights * keep).sum(0)
    return (inv_views * weights * keep).sum(0) / np.maximum(total, 1e-12), total, keep


def nanmedian_first_axis(x: np.ndarray) -> np.ndarray:
    """``np.nanmedian(x, axis=0)`` value for value (NaN where every entry is NaN, without its warning), by one sort:
    numpy's own takes a masked-array path on a short axis that cost seconds per sequence."""
    ordered = np.sort(x, axis=0)  # NaNs sort last
    count = (~np.isnan(x)).sum(0)
    low = np.take_along_axis(ordered, (np.maximum(count - 1, 0) // 2)[None], 0)[0]
    high = np.take_along_axis(ordered, (count // 2)[None], 0)[0]
    return (low + high) / 2  # NaN + NaN where no entry is finite


def _confidence(total_weight: np.ndarray) -> np.ndarray:
    """Per-pixel confidence from the fused views' total weight: one fully confident view with GOOD_PARALLAX_PX of
    parallax gives 0.63; agreeing views add."""
    return 1.0 - np.exp(-total_weight / GOOD_PARALLAX_PX**2)


def fill_holes(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Push-pull interpolation: every pixel with zero weight takes the weighted mean of a coarser level."""
    levels = [(values * weights, weights)]
    while min(levels[-1][0].shape) > 2:
        vw, w = levels[-1]
        size = (max(1, vw.shape[1] // 2), max(1, vw.shape[0] // 2))
        levels.append(
            (cv2.resize(vw, size, interpolation=cv2.INTER_AREA), cv2.resize(w, size, interpolation=cv2.INTER_AREA))
        )
    vw, w = levels[-1]
    filled = np.where(w > 0, vw / np.maximum(w, 1e-12), np.nan)
    if np.isnan(filled).all():
        return np.zeros_like(values)
    filled = np.where(np.isnan(filled), np.nanmean(filled), filled)
    for vw, w in reversed(levels[:-1]):
        up = cv2.resize(filled, (vw.shape[1], vw.shape[0]), interpolation=cv2.INTER_LINEAR)
        filled = np.where(w > 1e-6, vw / np.maximum(w, 1e-12), up)
    return filled.astype(np.float32)


class GeometricDepth:
    """Computes the prior frame by frame, caching flows between nearby frames."""

    def __init__(self, frames: FrameSet, config: GeometricConfig | None = None):
        self.frames = frames
        self.config = config or GeometricConfig()
        self.K = frames.intrinsics
        self._flow_of = DenseFlow(frames.width, frames.height, self.config.flow_preset, self.config.flow_min_side)
        self._gray: dict[int, np.ndarray] = {}
        self._texture: dict[int, np.ndarray] = {}
        self._flow: dict[tuple[int, int], np.ndarray] = {}
        self._orb = OrbMatcher()
        self._keypoints: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        self._uv = pixel_centres(frames.width, frames.height).astype(np.float32)
        self._rays = normalised_rays(self._uv, self.K)
        self._Kcv = self.K.matrix()
        self._Kcv[:2, 2] -= 0.5  # OpenCV: pixel centres at integers

    def _image(self, i: int) -> np.ndarray:
        if i not in self._gray:
            self._gray[i] = self._flow_of.prepare(self.frames.read(i))
        return self._gray[i]

    def texture(self, i: int) -> np.ndarray:
        """Per-pixel texture weight in [0, 1]: the structure tensor's smaller eigenvalue over a 5x5 window.

        Flow on untextured surfaces is smooth and forward-backward consistent, yet says nothing about motion.
        """
        if i not in self._texture:
            gray = cv2.cvtColor(self.frames.read(i), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
            gx, gy = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
            xx, yy, xy = (cv2.boxFilter(a, -1, (5, 5)) for a in (gx * gx, gy * gy, gx * gy))
            lam_min = 0.5 * (xx + yy - np.sqrt((xx - yy) ** 2 + 4 * xy * xy))
            self._texture[i] = np.clip(lam_min / self.config.min_texture, 0.0, 1.0)
        return self._texture[i]

    def flow(self, i: int, j: int) -> np.ndarray:
        """DIS flow from frame ``i`` to frame ``j``, ``[H, W, 2]`` pixels of the working resolution.

        DIS loses its way when a turn moves pixels by more than a few pixels per frame (its median error on a
        synthetic turn was half the motion). Such a pair's flow is found against ``j`` pre-warped by the
        rotation's homography ``K R K^-1``, so DIS only has to find the parallax (median error 0.17 px there).
        """
        if (i, j) not in self._flow:
            H = self._rotation_homography(i, j)
            a, b = self._image(i), self._image(j)
            self._flow[(i, j)] = self._flow_of(a, b) if H is None else self._flow_of.warped(a, b, H)
        return self._flow[(i, j)]

    def _features(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """ORB keypoints (working-resolution pixel coordinates, centres at +0.5) and descriptors of frame ``i``."""
        if i not in self._keypoints:
            self._keypoints[i] = self._orb.detect(self._image(i), self._flow_of.upsample)
        return self._keypoints[i]

    def _rotation_homography(self, i: int, j: int) -> np.ndarray | None:
        """The homography of the rotation from ``i`` to ``j`` (fitted to ORB matches), where that rotation
        moves pixels by more than :data:`PREWARP_PX`; ``None`` otherwise or without enough matches."""
        matched = self._orb.match(self._features(i), self._features(j))
        if matched is None:
            return None
        keep = homography_inliers(*matched)
        if keep is None:
            return None
        p1, p2 = matched[0][keep], matched[1][keep]
        K = self.K.matrix()
        H = K @ best_rotation(p1, p2, K) @ np.linalg.inv(K)
        moved = np.c_[p1, np.ones(len(p1))] @ H.T
        shift = np.linalg.norm(moved[:, :2] / moved[:, 2:] - p1, axis=1)
        return H if float(np.median(shift)) > PREWARP_PX else None

    def _forget_before(self, i: int) -> None:
        """Drop cached images no later frame can pair with, and flows both of whose frames are done (bounded
        memory on long videos)."""
        low = i - max(self.config.max_offset, *self.config.search_offsets, 0)
        for cache in (self._gray, self._texture, self._keypoints):
            for key in [k for k in cache if k < low]:
                del cache[key]
        for key in [k for k in self._flow if max(k) < i]:
            del self._flow[key]
        while len(self._flow) > FLOW_CACHE:
            del self._flow[next(iter(self._flow))]

    def two_view(self, i: int, j: int) -> TwoView | None | bool:
        """Triangulate frame ``i`` against frame ``j``.

        Returns:
            the view; ``False`` when a rotation alone explains the flow; ``None`` when the pair is unusable
            otherwise (too little overlap, no pose, too little parallax).
        """
        cfg, K = self.config, self.K
        fwd, bwd = self.flow(i, j), self.flow(j, i)
        target = self._uv + fwd
        fb_err, inside = forward_backward_error(self._uv, fwd, bwd)
        textured = self.texture(i)
        consistent = inside & (fb_err < cfg.fb_threshold_px) & (textured > 0.1)
        if consistent.mean() < 0.1:
            return None
        ys, xs = np.nonzero(consistent)
        step = max(1, len(ys) // 2000)
        p1 = self._uv[ys[::step], xs[::step]].astype(np.float64) - 0.5  # OpenCV: pixel centres at integers
        p2 = target[ys[::step], xs[::step]].astype(np.float64) - 0.5
        Kcv = self._Kcv
        # Plain RANSAC with a loose threshold gave a median translation-direction error of 10 degrees on a
        # synthetic corridor, and those poses distort the depth; USAC_ACCURATE at 0.5 px, 1 degree.
        E, mask = cv2.findEssentialMat(
            p1, p2, Kcv, method=cv2.USAC_ACCURATE, prob=0.999, threshold=cfg.pose_threshold_px
        )
        if E is None or E.shape != (3, 3) or mask is None or mask.mean() < 0.3:
            return None
        R, t = pose_from_essential(E, p1, p2, Kcv, mask)
        # A pair that a rotation alone explains (most pixels within ROTATION_EXPLAINS_PX) has no usable parallax:
        # it is skipped instead of triangulated. Otherwise parallax is the flow the pose's rotation leaves.
        R_only = best_rotation(p1, p2, Kcv)
        if (self._residuals(R_only, target)[consistent] < ROTATION_EXPLAINS_PX).mean() > 0.6:
            return False
        parallax = float(np.median(self._residuals(R, target)[consistent]))
        if not np.isfinite(parallax) or parallax < cfg.min_parallax_px:
            return None
        # Epipolar check on every pixel: reprojection into j against the flow target (infinite behind j).
        z, reproj = triangulate_along_rays(self._rays, target, K, R, t)
        valid = consistent & (z > 0) & (reproj < cfg.epipolar_threshold_px) & np.isfinite(z)
        confidence = np.where(valid, np.exp(-((fb_err / cfg.fb_threshold_px) ** 2)) * textured, 0.0)
        return TwoView(
            depth=np.where(valid, z, 0.0).astype(np.float32),
            confidence=confidence.astype(np.float32),
            parallax_px=parallax,
            flow_noise_px=float(np.median(fb_err[inside])),
            R=R,
            t=t,
            target=target,
        )

    def propagated(self, i: int, j: int, inv_j: np.ndarray, conf_j: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Frame ``j``'s measured inverse depth and confidence carried into frame ``i``, which has no parallax of
        its own; ``None`` where the flow between them is consistent on too little of ``i``.

        Each consistent pixel of ``i`` takes the value where its flow lands in ``j`` (nearest, so that edges do not
        blend near and far), its z-depth corrected for the rotation between the frames, at
        :data:`PROPAGATED_CONFIDENCE` times the source's confidence. A pair with no parallax is close to a pure
        rotation, which moves no point along its ray, so the carried depth is as good as the source's.
        """
        cfg = self.config
        fwd, bwd = self.flow(i, j), self.flow(j, i)
        fb_err, inside = forward_backward_error(self._uv, fwd, bwd)
        consistent = inside & (fb_err < cfg.fb_threshold_px)
        if consistent.mean() < 0.1:
            return None
        target = (self._uv + fwd).astype(np.float32)
        ys, xs = np.nonzero(consistent)
        step = max(1, len(ys) // 2000)
        R = best_rotation(self._uv[ys[::step], xs[::step]] - 0.5, target[ys[::step], xs[::step]] - 0.5, self._Kcv)
        maps = target[..., 0] - 0.5, target[..., 1] - 0.5  # OpenCV: pixel centres at integers
        inv = cv2.remap(inv_j.astype(np.float32), *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        conf = cv2.remap(conf_j.astype(np.float32), *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        # A point at inverse depth d on ray r_j of j is at z = (R^T r_j)_z / d in i (R maps i's rays to j's).
        rays_j = normalised_rays(target, self.K)
        z_factor = rays_j @ R[:, 2].astype(np.float32)
        good = consistent & (conf > 0.1) & (inv > 1e-6) & (z_factor > 1e-3)
        if good.mean() < 0.01:
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(good, inv / z_factor, 0.0).astype(np.float32)
        inv = np.maximum(fill_holes(inv, good.astype(np.float32)), 0.0)
        inv /= max(float(np.median(inv)), 1e-12)
        weight = np.exp(-((fb_err / cfg.fb_threshold_px) ** 2))
        confidence = PROPAGATED_CONFIDENCE * np.where(good, conf * weight, 0.05)
        return inv.astype(np.float32), confidence.astype(np.float32)

    def _repose(
        self, view: TwoView, inv: np.ndarray, mask: np.ndarray, R: np.ndarray, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The neighbour's pose re-estimated from the fused depth (points of frame i) and the flow targets."""
        ys, xs = np.nonzero(mask & (inv > 1e-6))
        if len(ys) < 50:
            return R, t
        step = max(1, len(ys) // 3000)
        ys, xs = ys[::step], xs[::step]
        points = self._rays[ys, xs] / inv[ys, xs, None]
        image = view.target[ys, xs].astype(np.float64) - 0.5
        rvec = cv2.Rodrigues(R.astype(np.float64))[0]
        ok, rvec, tvec = cv2.solvePnP(
            points.astype(np.float64),
            image,
            self._Kcv,
            None,
            rvec,
            t.astype(np.float64).reshape(3, 1),
            useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        if not ok or not np.all(np.isfinite(tvec)):
            return R, t
        return cv2.Rodrigues(rvec)[0], tvec[:, 0]

    def _residuals(self, R: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Per pixel, the distance between its flow target and where rotation ``R`` alone would move it."""
        K = self.K
        uv, _ = project(self._rays @ R.T.astype(np.float32), K)
        return vector_norm(target - uv)

    @staticmethod
    def _support(view: TwoView, views: list[TwoView]) -> float:
        others = []
        for other in views:
            if other is view:
                continue
            both = (view.confidence > 0.5) & (other.confidence > 0.5)
            others.append(_agreement(view, other, both) if both.sum() >= 50 else 0.0)
        return float(np.mean(others)) if others else 1.0

    def _views(self, i: int, offsets: list[int]) -> tuple[list[tuple[int, TwoView]], int]:
        """Frame i triangulated against each in-range neighbour ``i + offset``; also how many were rotations."""
        views, rotations = [], 0
        for j in (i + o for o in offsets):
            if 0 <= j < len(self.frames) and j != i:
                view = self.two_view(i, j)
                rotations += view is False
                if isinstance(view, TwoView):
                    views.append((j, view))
        return views, rotations

    def predict(self, i: int) -> tuple[np.ndarray, np.ndarray, bool, int]:
        """Inverse depth ``[H, W]`` (median 1), confidence ``[H, W]``, the low-parallax flag and the farthest
        neighbour used (frames; 0 when none) of frame ``i``."""
        n, cfg = len(self.frames), self.config
        self._forget_before(i)
        near = [o for o in range(-cfg.max_offset, cfg.max_offset + 1) if o and 0 <= i + o < n]
        found, rotations = self._views(i, near)
        shape = (self.frames.height, self.frames.width)
        # A camera turning in place: most near pairs are rotations, and what remains is flow error, not parallax.
        # Farther frames may have the baseline the near ones lack.
        if not found or rotations > len(near) / 2:
            tried, found = list(found), []
            for o in cfg.search_offsets:
                if len(found) >= cfg.min_views:
                    break
                views = self._views(i, [-o, o])[0]
                tried += views
                found += [(j, v) for j, v in views if v.parallax_px >= cfg.search_parallax_px]
            # Forward motion past distant surfaces: parallax grows slowly with the baseline, but a pair whose
            # parallax stands well above its own flow noise still triangulates.
            if not found:
                found = [(j, v) for j, v in tried if v.parallax_px >= cfg.noise_parallax_ratio * v.flow_noise_px]
        if not found:
            return np.ones(shape, np.float32), np.zeros(shape, np.float32), True, 0
        views = [v for _, v in found]
        offset = max(abs(j - i) for j, _ in found)
        # The reference fixes the scale. A pair with a wrong relative pose can look as good as any on its own,
        # so views vote: each scores by the share of pixels on which the others agree with it.
        scored = [(v, self._support(v, views)) for v in views]
        ref, _ = max(
            scored,
            key=lambda vs: vs[1] * (vs[0].confidence > 0.5).mean() * min(vs[0].parallax_px / GOOD_PARALLAX_PX, 1.0),
        )
        kept, inv_views, weights = [], [], []
        for view in views:
            both = (ref.confidence > 0.5) & (view.confidence > 0.5)
            if view is not ref and (both.sum() < 50 or _agreement(ref, view, both) < MIN_SUPPORT):
                continue
            scale = 1.0 if view is ref else float(np.median(ref.depth[both] / view.depth[both]))
            with np.errstate(divide="ignore"):
                inv_views.append(np.where(view.depth > 0, 1.0 / (view.depth * scale), 0.0))
            kept.append((view, view.R, view.t * scale))
            # Inverse depth from a view is about as precise as its parallax is large. The weight is per view, not
            # per pixel: a pixel's own angle carries its flow noise, and weighting by it would favour pixels
            # whose noise happens to enlarge the parallax, biasing far depths towards the camera.
            weights.append(view.confidence * view.parallax_px**2)
        inv_views, view_weights = np.stack(inv_views), np.stack(weights)
        fused, total, keep = _fuse(inv_views, view_weights)
        # Multi-view refinement: every neighbour's pose is re-estimated (PnP, from its two-view pose) against the
        # fused depth, its pixels are re-triangulated, and the views are fused again. The two-view poses of short
        # baselines are poor and distort the depth they triangulate; against depth that all views share, the
        # poses agree, and the per-view scale comes from the geometry instead of a median ratio.
        for _ in range(self.config.pose_rounds):
            good = _confidence(total) > 0.5
            for k, (view, R, t) in enumerate(kept):
                R, t = self._repose(view, fused, good & keep[k], R, t)
                kept[k] = (view, R, t)
                z, reproj = triangulate_along_rays(self._rays, view.target, self.K, R, t)
                with np.errstate(divide="ignore", invalid="ignore"):
                    inv_views[k] = np.where(
                        (view.depth > 0) & (z > 0) & (reproj < self.config.epipolar_threshold_px), 1.0 / z, 0.0
                    )
            fused, total, keep = _fuse(inv_views, np.where(inv_views > 0, view_weights, 0.0))
        confidence = _confidence(total)
        good = confidence > 0.1
        if good.mean() < 0.01:
            return np.ones(shape, np.float32), np.zeros(shape, np.float32), True, 0
        inv = np.where(good, fused, 0.0).astype(np.float32)
        inv = np.maximum(fill_holes(inv, good.astype(np.float32)), 0.0)
        inv /= max(float(np.median(inv)), 1e-12)
        # Filled pixels are interpolations: they keep a little confidence.
        return inv.astype(np.float32), np.where(good, confidence, 0.05).astype(np.float32), False, offset
