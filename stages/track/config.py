"""The options of the FBA tracker and of the global bundle adjustment after it: plain dataclasses, apart from the
solvers (which need torch), so that ``dpsr track --method colmap`` and the CLI's parsing start without importing it."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LMConfig:
    """Solver options.

    Attributes:
        iterations: LM iterations per level, coarse to fine.
        cauchy: scale of the Cauchy robust cost, in feature-residual units (features are unit vectors).
        lambda_init: initial damping.
        lambda_reject: a rejected step raises the damping to at least this. The damping is relative to
            ``diag H``, so a step retried at a smaller one is almost the step just rejected.
        tolerance: stop when the update's norm falls below this (twist units: 1e-4 rad is about 0.01 px at
            160 px wide).
    """

    iterations: tuple[int, ...] = (12, 12, 12)
    cauchy: float = 0.3
    lambda_init: float = 1e-3
    lambda_reject: float = 0.1
    tolerance: float = 1e-4


@dataclass
class WindowConfig:
    """Options of the windowed bundle adjustment.

    Attributes:
        keyframes: keyframes in the window (0 turns the adjustment off; see README, dpsr track).
        fixed: oldest keyframes of the window whose poses are held fixed (they hold the gauge: pose and scale).
        iterations: LM iterations per feature level.
        levels: feature levels used, counted from the finest (2: the two finest).
        cauchy: scale of the Cauchy robust cost, in feature-residual units.
        scale_prior: weight of the pull of each keyframe's log-scale offset towards its start.
        exponent_prior: weight of the pull of the window's shape exponent towards 1.
        tolerance: a level stops when a step lowers the cost by less than this share.
        max_correction_deg, max_correction_depth: an adjustment that moves a keyframe by more than this rotation
            (degrees) or this translation (x the keyframe's median depth) is rejected: that is farther than
            tracking can be off between two keyframes, and a fast turn's window, with short baselines, can slide
            into a wrong minimum of lower cost.
    """

    keyframes: int = 5
    fixed: int = 2
    iterations: int = 8
    levels: int = 2
    cauchy: float = 0.3
    scale_prior: float = 1e-6
    exponent_prior: float = 1e-3
    tolerance: float = 1e-3
    max_correction_deg: float = 2.0
    max_correction_depth: float = 0.05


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
class GlobalBAConfig:
    """Options of the global bundle adjustment.

    Attributes:
        corners: corners tracked at a time; new ones are detected where tracks were lost (0: no global pass).
        stride: every this many frames one is adjusted (the cost grows with the square of the frames adjusted).
        stride_turn_deg: a frame is adjusted sooner once the camera turned this much since the last one, degrees.
        fb_threshold_px: a corner whose forward-backward Lucas-Kanade round trip misses by more ends its track, pixels.
        min_track: frames a track needs to be triangulated.
        max_observations: observations kept per track, evenly spaced along it (cost grows with their square).
        min_parallax_deg: largest angle between a track's rays and their mean a point needs to be triangulated,
            degrees. A track with less is a far point: it starts at the triangulated points' median depth along its
            first ray, and holds the rotations (and the translations as far as its parallax allows).
        far_points: adjust the tracks below ``min_parallax_deg`` as far points; off, they are dropped.
        max_error_px: reprojection error at the tracker's poses above which a whole track is dropped, pixels, at
            least; the gate widens to ``error_gate_ratio`` times the median track's largest error where the
            tracker's poses are that much less exact (hand-held real footage), up to ``max_error_gate_px``.
        error_gate_ratio, max_error_gate_px: see ``max_error_px``.
        cauchy_px: scale of the Cauchy loss on reprojection errors, pixels.
        iterations: Levenberg-Marquardt iterations at most.
        tolerance: iterations stop once a step lowers the cost by less than this share.
        min_frame_observations: a frame with fewer observations is not adjusted (it follows its neighbours).
        min_link_points: points that must span the step between two consecutive adjusted frames (seen at or before
            the one and at or after the other) for the corners to fix it; across a step with fewer (a turn the
            corner tracks did not survive) the tracker's relative pose is held.
    """

    corners: int = 300
    stride: int = 3
    stride_turn_deg: float = 3.0
    fb_threshold_px: float = 0.5
    min_track: int = 3
    max_observations: int = 20
    min_parallax_deg: float = 1.0
    far_points: bool = True
    max_error_px: float = 3.0
    error_gate_ratio: float = 3.0
    max_error_gate_px: float = 6.0
    cauchy_px: float = 1.0
    iterations: int = 150
    tolerance: float = 1e-6
    min_frame_observations: int = 8
    min_link_points: int = 10
