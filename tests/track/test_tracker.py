"""The FBA tracker: the choice among a pair's starts, and its depth-scale fit: the shape gate (a frame whose
depth prior has the wrong shape carries the map's points on), and the fit of a frame whose prior is confident
nowhere the map lands."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from stages.common.datasets import load_ground_truth
from stages.common.frames import load_frames
from stages.common.geometry import motion
from stages.track.config import FBAConfig, LMConfig, WindowConfig
from stages.track.fba import AlignResult
from stages.track.features import load_unet
from stages.track.tracker import Tracker, _robust_slope, motion_jumps


def test_robust_slope_ignores_a_few_wild_points():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.0, 1.0, 300)
    y = 0.4 * x + 0.2 + rng.normal(0, 0.01, 300)
    y[:30] = rng.uniform(-5, 5, 30)  # 10 % wild points
    assert _robust_slope(x, y) == pytest.approx(0.4, abs=0.03)


def _track(frames, inv, gate: float, conf: np.ndarray | None = None):
    conf = np.ones_like(inv) if conf is None else conf
    config = FBAConfig(shape_gate=gate, window=WindowConfig(keyframes=0))
    return Tracker(frames, inv, conf, load_unet(), config).run()


def _step_errors(result, gt_c2w) -> np.ndarray:
    """Per-step translation error, with the estimate brought to the truth's scale by its first step."""
    est = np.linalg.norm(np.diff(result.c2w[:, :3, 3], axis=0), axis=1)
    truth = np.linalg.norm(np.diff(gt_c2w[:, :3, 3], axis=0), axis=1)
    return np.abs(est * truth[0] / est[0] - truth)


@pytest.mark.parametrize("corrupt", ["flattened", "inverted"])
def test_a_wrong_shaped_prior_is_gated_and_its_frame_carries_the_map(tiny_scene, corrupt):
    """Exact inverse-depth priors, except frame 5's: flattened (raised to 0.2, as a wrong two-view pose in a fast
    turn leaves it) or inverted (near and far swapped). Only frame 5 may carry the map's points, and the steps
    after it must stay as accurate as with the clean prior; without the gate they get worse."""
    frames = load_frames(tiny_scene)
    gt = load_ground_truth(tiny_scene)
    gt_c2w = gt.c2w[gt.match(frames.names)]
    inv = np.stack([1.0 / gt.depth_m(k) for k in gt.match(frames.names)]).astype(np.float32)
    bad = inv.copy()
    bad[5] = inv[5] ** 0.2 if corrupt == "flattened" else 1.0 / inv[5]

    clean = _track(frames, inv, 0.6)
    gated = _track(frames, bad, 0.6)
    ungated = _track(frames, bad, 0.0)

    assert not clean.prior_carried.any()
    assert np.flatnonzero(gated.prior_carried).tolist() == [5]
    assert gated.prior_slope[5] < 0.6 and np.all(gated.prior_slope[np.r_[1:5, 6:12]] > 0.9)
    after = slice(5, None)  # steps 5->6 onwards use frame 5's points
    clean_error, gated_error, ungated_error = (_step_errors(r, gt_c2w)[after].max() for r in (clean, gated, ungated))
    assert gated_error < 1.5 * clean_error + 1e-3, (clean_error, gated_error)
    assert ungated_error > 2 * gated_error, (gated_error, ungated_error)


def test_a_frame_of_little_confident_prior_is_still_fitted_to_the_map(tiny_scene):
    """Frame 5's prior is the truth at another normalisation (3x the inverse depth), at a confidence (0.5) below
    the scale fit's threshold: it must be fitted on its usable points, not take frame 4's scale, which would
    shrink every later step by 3."""
    frames = load_frames(tiny_scene)
    gt = load_ground_truth(tiny_scene)
    gt_c2w = gt.c2w[gt.match(frames.names)]
    inv = np.stack([1.0 / gt.depth_m(k) for k in gt.match(frames.names)]).astype(np.float32)
    inv[5] *= 3.0
    conf = np.ones_like(inv)
    conf[5] = 0.5

    result = _track(frames, inv, 0.6, conf)

    assert result.depth_scale[5, 0] * 3.0 == pytest.approx(result.depth_scale[4, 0], rel=0.05)
    truth = np.linalg.norm(np.diff(gt_c2w[:, :3, 3], axis=0), axis=1)
    assert _step_errors(result, gt_c2w)[5:].max() < 0.1 * truth.mean()


def test_a_pair_keeps_the_best_pose_seen_and_tries_the_identity_only_when_needed(tiny_scene):
    """The solver is scripted: each solve (velocity coarse to fine, velocity at the finer levels only, constant
    acceleration at the finer levels, a start at the finest level alone, the identity) returns its own pose at
    a given inlier share, and each pose, solved or not, has a given cost on the shared points. The lowest cost
    wins; a start that ranks first is solved at the finest level alone; the accelerated start is solved only
    when it differs from the velocity guess, the identity only when the best did not converge cleanly, and the
    ORB start only when the identity did not either."""
    frames = load_frames(tiny_scene)
    inv = np.ones((len(frames), frames.height, frames.width), np.float32)
    tracker = Tracker(frames, inv, np.ones_like(inv), load_unet(), FBAConfig())
    lm = LMConfig()
    fine_only = LMConfig(iterations=(0,) + tuple(lm.iterations[1:]))
    velocity = np.eye(4)
    velocity[2, 3] = 0.1
    turned = velocity.copy()
    turned[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(2.0), 0.0]))[0]
    kinds = ["full", "fine", "accelerated", "finest", "identity", "feature"]
    solved = {kind: np.eye(4) for kind in kinds}
    for n, kind in enumerate(kinds):
        solved[kind][0, 3] = n + 1.0  # each solve ends at a pose of its own
    anchor = SimpleNamespace(median_depth=2.0, has_depth=True, index=0)
    feature_start = np.eye(4)
    feature_start[1, 3] = 0.5
    tracker._feature_start = lambda anchor, b: feature_start

    def kind_of(T: np.ndarray) -> str:
        named = {
            **{f"{k} solved": v for k, v in solved.items()},
            "velocity start": velocity,
            "accelerated start": turned,
        }
        return next(name for name, pose in named.items() if np.allclose(T, pose))

    def scripted(costs: dict[str, float], inliers: dict[str, float], tried: list[str]):
        def align(anchor, b, T0, config):
            kind = (
                "identity"
                if np.allclose(T0, np.eye(4))
                else "feature"
                if np.allclose(T0, feature_start)
                else "finest"
                if config.iterations[1] == 0
                else "accelerated"
                if np.allclose(T0, turned)
                else "fine"
                if config.iterations[0] == 0
                else "full"
            )
            tried.append(kind)
            return AlignResult(
                torch.tensor(solved[kind], dtype=torch.float32),
                costs[f"{kind} solved"],
                1.0,
                10,
                inliers.get(kind, 0.9),
                [],
            )

        def shared(anchor, b, poses):
            return np.array([costs[kind_of(T.double().numpy())] for T in poses])

        return align, shared

    costs = {
        "full solved": 0.02,
        "fine solved": 0.01,
        "accelerated solved": 0.005,
        "finest solved": 0.004,
        "identity solved": 0.001,
        "feature solved": 0.0005,
        "velocity start": 0.03,
        "accelerated start": 0.03,
    }
    cases = [  # (costs, inlier shares, the accelerated guess) -> the pose kept, the solves tried
        (costs, {}, None, "fine", ["full", "fine"]),
        (costs, {}, turned, "accelerated", ["full", "fine", "accelerated"]),
        (costs, {}, velocity, "fine", ["full", "fine"]),  # no different from the velocity guess: not solved again
        (
            {**costs, "full solved": 0.005, "accelerated solved": 0.02},
            {},
            turned,
            "full",
            ["full", "fine", "accelerated"],
        ),
        ({**costs, "accelerated start": 0.003}, {}, turned, "finest", ["full", "fine", "accelerated", "finest"]),
        ({**costs, "velocity start": 0.002}, {}, None, "finest", ["full", "fine", "finest"]),
        (costs, {"fine": 0.2}, None, "identity", ["full", "fine", "identity"]),
        (
            {**costs, "identity solved": 0.05, "feature solved": 0.06},
            {"fine": 0.2},
            None,
            "fine",
            ["full", "fine", "identity", "feature"],
        ),
        ({**costs, "identity solved": 0.05}, {"fine": 0.2}, None, "feature", ["full", "fine", "identity", "feature"]),
        (
            {**costs, "identity solved": 0.05},
            {"fine": 0.2, "identity": 0.2},
            None,
            "feature",
            ["full", "fine", "identity", "feature"],
        ),
        # A wrong motion model loses the scene: no point in view, so no shared point to rank on (both cost 0);
        # the identity, which sees the scene, wins.
        (
            {**costs, "fine solved": 0.0, "identity solved": 0.0},
            {"full": 0.0, "fine": 0.0},
            None,
            "identity",
            ["full", "fine", "identity"],
        ),
    ]
    for costs_, inliers, accelerated, kept, starts in cases:
        tried: list[str] = []
        tracker._align, tracker._shared_costs = scripted(costs_, inliers, tried)
        best = tracker._solve_pair(anchor, 1, velocity, lm, fine_only, accelerated)
        assert np.allclose(best.T.double().numpy(), solved[kept]), (costs_, inliers, kept)
        assert tried == starts, (costs_, inliers, tried)


def test_a_relocalisation_that_slides_far_from_the_motion_model_is_refused(tiny_scene):
    """On a blank wall any pose fits: a solve from the motion model's pose that ends far from it is not a
    relocalisation; one from the matches' start is (the matches are the evidence), and a solve that stays near
    the model's pose is too."""
    frames = load_frames(tiny_scene)
    inv = np.ones((len(frames), frames.height, frames.width), np.float32)
    tracker = Tracker(frames, inv, np.ones_like(inv), load_unet(), FBAConfig())
    key = SimpleNamespace(index=0, median_depth=1.0)
    c2w = np.repeat(np.eye(4)[None], 3, 0)
    far = np.eye(4)
    far[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(60.0), 0.0]))[0]
    near = np.eye(4)
    near[2, 3] = 0.01

    def solving_to(T: np.ndarray):
        return lambda anchor, b, T0, config: AlignResult(torch.tensor(T, dtype=torch.float32), 0.001, 0.01, 10, 0.9, [])

    lm = LMConfig()
    fine_only = LMConfig(iterations=(0,) + tuple(lm.iterations[1:]))
    tracker._feature_start = lambda anchor, b: None
    tracker._align = solving_to(far)
    assert tracker._relocalise([key], c2w, 1, 2, np.eye(4), lm, fine_only) is None
    tracker._align = solving_to(near)
    located = tracker._relocalise([key], c2w, 1, 2, np.eye(4), lm, fine_only)
    assert located is not None and np.allclose(located[1], near, atol=1e-6)
    tracker._feature_start = lambda anchor, b: far
    tracker._align = solving_to(far)
    located = tracker._relocalise([key], c2w, 1, 2, np.eye(4), lm, fine_only)
    assert located is not None and np.allclose(located[1], far, atol=1e-6)


def test_the_jump_test_widens_with_the_frames_since_its_history():
    """A turn that speeds up while the tracker cannot see (a blank wall at a corner) is not a jump once the
    history is stale; a wild one still is, and a fresh history keeps the tight margin."""
    config = FBAConfig()
    history = [(0.02, 0.5)] * 5

    def turn(degrees: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(degrees), 0.0]))[0]
        T[2, 3] = 0.02
        return T

    assert motion_jumps(turn(9.0), history, 1.0, config)
    assert not motion_jumps(turn(9.0), history, 1.0, config, stale=14)
    assert motion_jumps(turn(60.0), history, 1.0, config, stale=14)
    assert not motion_jumps(turn(1.0), history, 1.0, config)


def _turn(degrees: float, forward: float = 0.02) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(degrees), 0.0]))[0]
    T[2, 3] = forward
    return T


def test_in_a_fast_turn_the_start_from_matches_is_always_solved_at_the_finer_levels(tiny_scene):
    """Turning 6 degrees a frame, the ORB start joins the motion model's even though they converged cleanly,
    and is solved without the coarse level; it wins where it ends cheaper. Turning slowly it is not tried."""
    frames = load_frames(tiny_scene)
    inv = np.ones((len(frames), frames.height, frames.width), np.float32)
    tracker = Tracker(frames, inv, np.ones_like(inv), load_unet(), FBAConfig())
    lm = LMConfig()
    fine_only = LMConfig(iterations=(0,) + tuple(lm.iterations[1:]))
    anchor = SimpleNamespace(median_depth=2.0, has_depth=True, index=0)
    from_matches = _turn(6.5)
    tracker._feature_start = lambda anchor, b: from_matches
    tried: list[tuple[bool, bool]] = []  # (from the matches, coarse level run)

    def align(anchor, b, T0, config):
        matched = np.allclose(T0, from_matches)
        tried.append((matched, config.iterations[0] > 0))
        T = _turn(6.4 if matched else 6.1)
        return AlignResult(torch.tensor(T, dtype=torch.float32), 0.001 if matched else 0.002, 0.01, 10, 0.9, [])

    tracker._align = align
    # On the shared points, a pose costs its distance from the true turn, 6.4 degrees.
    tracker._shared_costs = lambda anchor, b, poses: np.array([abs(motion(T.double().numpy())[1] - 6.4) for T in poses])
    best = tracker._solve_pair(anchor, 1, _turn(6.0), lm, fine_only)
    assert tried == [(False, True), (False, False), (True, False)]
    assert motion(best.T.double().numpy())[1] == pytest.approx(6.4, abs=1e-3)
    tried.clear()
    tracker._solve_pair(anchor, 1, _turn(1.0), lm, fine_only)
    assert tried == [(False, True), (False, False)]


def test_a_flagged_turn_is_kept_where_the_matches_confirm_its_rotation(tiny_scene):
    """A turn that speeds up past the jump test's history of slow pairs is kept when the ORB start gives the same
    rotation (within a degree), not when it gives another, nor when the translation jumped as well."""
    frames = load_frames(tiny_scene)
    inv = np.ones((len(frames), frames.height, frames.width), np.float32)
    tracker = Tracker(frames, inv, np.ones_like(inv), load_unet(), FBAConfig())
    anchor = SimpleNamespace(median_depth=1.0, has_depth=True, index=0)
    history = [(0.02, 2.0)] * 5
    solved = _turn(10.0)
    assert motion_jumps(solved, history, 1.0, tracker.config)
    for matched, kept in ((_turn(10.6, 0.0), True), (_turn(13.0), False), (None, False)):
        tracker._feature_start = lambda anchor, b, T=matched: T
        assert tracker._turn_confirmed(anchor, 1, solved, history, 1.0, 1) is kept
    tracker._feature_start = lambda anchor, b: _turn(10.0)
    assert not tracker._turn_confirmed(anchor, 1, _turn(10.0, forward=0.5), history, 1.0, 1)
