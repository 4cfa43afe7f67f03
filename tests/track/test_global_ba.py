"""The global bundle adjustment: its Schur-reduced step against the dense normal equations, pose recovery on a
synthetic scene, and corner tracks on frames with a known shift."""

import cv2
import numpy as np
import pytest

from stages.common.frames import FrameOptions
from stages.common.geometry import Intrinsics, invert_pose, se3_exp, so3_exp, so3_log
from stages.track.global_ba import (
    GlobalBAConfig,
    PointTracks,
    _jacobians,
    _LinkPrior,
    _pose_between,
    _ReducedSystem,
    bundle_adjust,
    reprojection,
    step_uncertainty,
    track_corners,
    triangulate,
    usable_tracks,
    weak_links,
)

K = Intrinsics(80.0, 80.0, 48.0, 36.0)
WIDTH, HEIGHT = 96, 72


def _scene(
    n_frames: int,
    n_points: int,
    seed: int = 0,
    noise_px: float = 0.0,
    step: tuple[float, float, float] = (0.05, 0.0, 0.2),
    turn_deg: float = 1.0,
    n_far: int = 0,
):
    """Cameras walking forward (``step`` a frame) and turning slightly (``turn_deg`` a frame) through random points,
    and ``n_far`` points 30 times farther; every visible point observed. Returns the poses, the points seen at least
    twice and their tracks."""
    rng = np.random.default_rng(seed)
    n_points += n_far
    X = np.stack([rng.uniform(-3, 3, n_points), rng.uniform(-2, 2, n_points), rng.uniform(4, 14, n_points)], 1)
    X[n_points - n_far :] *= 30
    c2w = np.tile(np.eye(4), (n_frames, 1, 1))
    for k in range(n_frames):
        c2w[k, :3, :3] = so3_exp(np.radians([0.0, turn_deg * k, 0.0]))
        c2w[k, :3, 3] = np.asarray(step) * k
    point = np.repeat(np.arange(n_points), n_frames)
    frame = np.tile(np.arange(n_frames), n_points)
    everything = PointTracks(point, frame, np.zeros((len(point), 2)), n_points)
    P, r = reprojection(invert_pose(c2w), X, everything, K)
    visible = (P[:, 2] > 0.5) & (r[:, 0] >= 0) & (r[:, 0] < WIDTH) & (r[:, 1] >= 0) & (r[:, 1] < HEIGHT)
    everything.uv = r + rng.normal(0, noise_px, r.shape) if noise_px else r
    seen = everything.subset(visible)
    twice = seen.lengths() >= 2
    kept = np.unique(point[visible])[twice]
    return c2w, X[kept], seen.subset(twice[seen.point])


def test_jacobians_match_finite_differences():
    c2w, X, tracks = _scene(3, 10, seed=6)
    w2c = invert_pose(c2w)
    P, r = reprojection(w2c, X, tracks, K)
    Jc, Jp = _jacobians(w2c, P, tracks, K)
    eps = 1e-6
    for i in range(6):
        twist = np.zeros(6)
        twist[i] = eps
        moved = np.stack([se3_exp(twist) @ T for T in w2c])
        numeric = (reprojection(moved, X, tracks, K)[1] - r) / eps
        np.testing.assert_allclose(Jc[:, :, i], numeric, rtol=1e-4, atol=1e-3)
    for i in range(3):
        shifted = X.copy()
        shifted[:, i] += eps
        numeric = (reprojection(w2c, shifted, tracks, K)[1] - r) / eps
        np.testing.assert_allclose(Jp[:, :, i], numeric, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("sequential", [False, True])
def test_reduced_step_matches_the_dense_damped_normal_equations(sequential):
    """The Schur-complement step against the full damped normal equations, solved densely. ``sequential``: each
    point is seen by at most three neighbouring frames (as corner tracks are), so far cameras share no point and
    the reduced system is sparse."""
    n_frames = 8 if sequential else 5
    c2w, X, tracks = _scene(n_frames, 60 if sequential else 25, seed=1)
    if sequential:
        near = np.abs(tracks.frame - tracks.point % n_frames) <= 1
        keep = near & (np.bincount(tracks.point[near], minlength=tracks.n_points) >= 2)[tracks.point]
        X = X[np.unique(tracks.point[keep])]  # subset renumbers the points it keeps, in order
        tracks = tracks.subset(keep)
    rng = np.random.default_rng(2)
    X0 = X + rng.normal(0, 0.05, X.shape)
    w2c = invert_pose(c2w)
    P, r = reprojection(w2c, X0, tracks, K)
    Jc, Jp = _jacobians(w2c, P, tracks, K)
    weights = rng.uniform(0.3, 1.0, len(r))
    slot = np.r_[-1, -1, np.arange(n_frames - 2)]  # two gauge frames
    damping = 0.05
    system = _ReducedSystem(tracks, slot)
    if sequential:
        assert system.n_blocks < system.n**2  # cameras three apart are not coupled
    d_cam, d_point = system.solve(Jc, Jp, weights, r, damping)
    # Dense reference: every residual row against every free parameter.
    n_obs, n_cam = len(r), n_frames - 2
    J = np.zeros((2 * n_obs, 6 * n_cam + 3 * tracks.n_points))
    for o in range(n_obs):
        s = slot[tracks.frame[o]]
        if s >= 0:
            J[2 * o : 2 * o + 2, 6 * s : 6 * s + 6] = Jc[o]
        J[2 * o : 2 * o + 2, 6 * n_cam + 3 * tracks.point[o] : 6 * n_cam + 3 * tracks.point[o] + 3] = Jp[o]
    Wd = np.repeat(weights, 2)
    H = J.T @ (Wd[:, None] * J)
    g = J.T @ (Wd * r.reshape(-1))
    step = -np.linalg.solve(H + damping * np.diag(np.diag(H)) + 1e-9 * np.eye(len(H)), g)
    np.testing.assert_allclose(d_cam.reshape(-1), step[: 6 * n_cam], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(d_point.reshape(-1), step[6 * n_cam :], rtol=1e-6, atol=1e-9)


def test_bundle_adjustment_undoes_a_scale_walk():
    c2w, X, tracks = _scene(14, 200, seed=3, noise_px=0.05)
    rng = np.random.default_rng(4)
    start = c2w.copy()
    for k in range(2, len(c2w)):  # the first two frames are the gauge
        start[k, :3, 3] = c2w[k, :3, 3] * (1 + 0.03 * k)
        start[k, :3, :3] = so3_exp(rng.normal(0, np.radians(0.7), 3)) @ c2w[k, :3, :3]
    X0, _ = triangulate(start, tracks, K)
    adjusted = np.ones(len(c2w), bool)
    adjusted[:2] = False
    config = GlobalBAConfig(iterations=30, tolerance=1e-9)
    refined, X1, iterations = bundle_adjust(start, X0, tracks, K, config, adjusted)
    error_before = np.linalg.norm(start[:, :3, 3] - c2w[:, :3, 3], axis=1).max()
    error_after = np.linalg.norm(refined[:, :3, 3] - c2w[:, :3, 3], axis=1).max()
    assert error_before > 0.2
    assert error_after < 0.02, (error_before, error_after, iterations)
    np.testing.assert_allclose(refined[:2], c2w[:2], atol=1e-12)
    assert np.median(np.linalg.norm(reprojection(invert_pose(refined), X1, tracks, K)[1], axis=1)) < 0.1


def test_link_prior_normal_equations_match_finite_differences():
    rng = np.random.default_rng(0)
    w2c = se3_exp(rng.normal(0, 0.5, (5, 6)))
    reference = se3_exp(rng.normal(0, 1e-3, (5, 6))) @ w2c
    slot = np.array([-1, 0, 1, -1, 2])  # frames 0 and 3 held
    prior = _LinkPrior(reference, np.array([[0, 1], [1, 2], [2, 4], [3, 4]]), slot, 0.3, 1.0)
    H, g = prior.normal_equations(w2c)
    e = prior.residuals(w2c).ravel()
    J = np.zeros((len(e), 18))
    eps = 1e-7
    for frame in (1, 2, 4):
        for i in range(6):
            twist = np.zeros(6)
            twist[i] = eps
            moved = w2c.copy()
            moved[frame] = se3_exp(twist) @ w2c[frame]
            J[:, 6 * slot[frame] + i] = (prior.residuals(moved).ravel() - e) / eps
    np.testing.assert_allclose(H.toarray(), J.T @ J, rtol=1e-3, atol=1e-3 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(g, J.T @ e, rtol=1e-3, atol=1e-3 * np.abs(J.T @ e).max())


def _cut_scene():
    """A 14-frame walk whose points are seen either up to frame 6 or from frame 7 on, but for the few that span
    the step 6 -> 7 (a fast turn the corner tracks did not survive); those are 2 px off after it."""
    c2w, X, tracks = _scene(14, 300, seed=0, noise_px=0.3)
    spanning = np.isin(tracks.point, [0, 1, 2])
    keep = spanning | ((tracks.point % 2 == 0) & (tracks.frame <= 6)) | ((tracks.point % 2 == 1) & (tracks.frame >= 7))
    keep &= (np.bincount(tracks.point[keep], minlength=tracks.n_points) >= 2)[tracks.point]
    X = X[np.unique(tracks.point[keep])]
    tracks = tracks.subset(keep)
    before = np.isin(tracks.point, np.unique(tracks.point[tracks.frame <= 6]))
    tracks.uv[before & (tracks.frame >= 7)] += 2.0
    return c2w, X, tracks


def test_weak_links_are_the_steps_few_points_span_and_the_steps_across_them():
    _, _, tracks = _cut_scene()
    posed = np.ones(14, bool)
    np.testing.assert_array_equal(weak_links(tracks, posed, 10), [[5, 7], [6, 7], [6, 8]])
    posed[7] = False  # the links run between posed frames
    np.testing.assert_array_equal(weak_links(tracks, posed, 10), [[5, 8], [6, 8], [6, 9]])
    assert len(weak_links(tracks, np.ones(14, bool), 1)) == 0


def test_bundle_adjustment_holds_a_weak_link_at_the_trackers_relative_pose():
    c2w, _, tracks = _cut_scene()
    rng = np.random.default_rng(5)
    start = c2w.copy()  # the tracker's poses: 0.3 degrees and 5 mm off
    for k in range(2, len(c2w)):
        start[k, :3, :3] = so3_exp(rng.normal(0, np.radians(0.3), 3)) @ c2w[k, :3, :3]
        start[k, :3, 3] += rng.normal(0, 0.005, 3)
    X0, _ = triangulate(start, tracks, K)
    adjusted = np.ones(len(c2w), bool)
    adjusted[:2] = False
    config = GlobalBAConfig(iterations=50, tolerance=1e-9)

    def cut_error_deg(poses):
        relative = invert_pose(poses[6]) @ poses[7]
        truth = invert_pose(c2w[6]) @ c2w[7]
        return np.degrees(np.linalg.norm(so3_log(relative[:3, :3].T @ truth[:3, :3])))

    links = weak_links(tracks, np.ones(len(c2w), bool), config.min_link_points)
    held = bundle_adjust(start, X0, tracks, K, config, adjusted, links)[0]
    free = bundle_adjust(start, X0, tracks, K, config, adjusted)[0]
    assert cut_error_deg(held) < cut_error_deg(start) + 0.1
    assert np.linalg.norm(held[:, :3, 3] - c2w[:, :3, 3], axis=1).max() < 0.1
    # Without the links the two points across the cut turn the frames after it as a block.
    assert cut_error_deg(free) > 2.0
    assert np.linalg.norm(free[:, :3, 3] - c2w[:, :3, 3], axis=1).max() > 0.3


def test_tracks_without_parallax_start_as_far_points_at_the_median_depth():
    c2w, X, tracks = _scene(8, 60, seed=11, n_far=200)
    config = GlobalBAConfig(max_observations=100)
    usable = usable_tracks(c2w, tracks, K, config)
    kept = _original_points(tracks, usable.tracks)
    np.testing.assert_array_equal(usable.far, triangulate(c2w, tracks, K)[1][kept] < config.min_parallax_deg)
    truly_far = np.linalg.norm(X - c2w[0, :3, 3], axis=1) > 100
    assert usable.far[truly_far[kept]].all()
    assert usable.far.sum() > 30 and (~usable.far).sum() > 30, (usable.far.sum(), (~usable.far).sum())
    P, r = reprojection(invert_pose(c2w), usable.points, usable.tracks, K)
    first = np.r_[True, usable.tracks.point[1:] != usable.tracks.point[:-1]]
    far_first = first & usable.far[usable.tracks.point]
    np.testing.assert_allclose(r[far_first], 0.0, atol=1e-9)  # on the ray of its first observation
    median = np.median(P[~usable.far[usable.tracks.point], 2])
    np.testing.assert_allclose(P[far_first, 2], median, rtol=1e-9)
    without = usable_tracks(c2w, tracks, K, GlobalBAConfig(max_observations=100, far_points=False))
    np.testing.assert_array_equal(_original_points(tracks, without.tracks), kept[~usable.far])

    # Too few triangulated points to give the depth: the far tracks are dropped, as without far points.
    c2w, _, tracks = _scene(8, 12, seed=11, n_far=200)
    few = usable_tracks(c2w, tracks, K, config)
    assert not few.far.any() and few.tracks.n_points < 20


def test_far_points_hold_the_rotations():
    """Few near points and many far ones: adjusting the far points as well brings the rotations closer, over five
    scenes (on one of them it gains nothing)."""
    error = {False: [], True: []}
    for seed in range(12, 17):
        c2w, _, tracks = _scene(10, 30, seed=seed, noise_px=0.2, n_far=300)
        rng = np.random.default_rng(13)
        start = c2w.copy()
        for k in range(2, len(c2w)):
            start[k, :3, :3] = so3_exp(rng.normal(0, np.radians(0.15), 3)) @ c2w[k, :3, :3]
        adjusted = np.ones(len(c2w), bool)
        adjusted[:2] = False
        for far_points in (False, True):
            config = GlobalBAConfig(max_observations=100, far_points=far_points)
            usable = usable_tracks(start, tracks, K, config)
            assert usable.far.any() == far_points
            refined = bundle_adjust(start, usable.points, usable.tracks, K, config, adjusted)[0]
            error[far_points] += [
                np.degrees(np.linalg.norm(so3_log(refined[k, :3, :3].T @ c2w[k, :3, :3]))) for k in range(2, len(c2w))
            ]
    assert np.mean(error[True]) < 0.75 * np.mean(error[False]), (np.mean(error[True]), np.mean(error[False]))


def test_frames_between_adjusted_ones_are_posed_on_the_points():
    """A frame left out of the adjustment is solved on the adjusted points it sees, from the pose its neighbours'
    corrections gave it; one that sees too few keeps that pose."""
    c2w, X, seen = _scene(9, 200, seed=8, noise_px=0.05)
    tracks = PointTracks(seen.point, seen.frame, seen.uv, seen.n_points)  # the root of the subsets below
    rng = np.random.default_rng(9)
    followed = c2w.copy()
    between = np.array([1, 2, 4, 5, 7, 8])
    for k in between:  # the tracker's steps between adjusted frames, a few centimetres and a degree off
        followed[k, :3, 3] += rng.normal(0, 0.03, 3)
        followed[k, :3, :3] = so3_exp(rng.normal(0, np.radians(1.0), 3)) @ c2w[k, :3, :3]
    moved = np.ones(len(c2w), bool)
    moved[between] = False
    adjusted_points = tracks.subset(moved[tracks.frame])
    points = X[adjusted_points.point_ids]  # every point is seen by some adjusted frame here
    assert adjusted_points.n_points == len(X)
    posed, count = _pose_between(followed, moved, tracks, adjusted_points, points, K, GlobalBAConfig(), 3.0)
    assert count == len(between)
    np.testing.assert_array_equal(posed[moved], followed[moved])
    centre_error = np.linalg.norm(posed[between, :3, 3] - c2w[between, :3, 3], axis=1)
    assert centre_error.max() < 0.01 < np.linalg.norm(followed[between, :3, 3] - c2w[between, :3, 3], axis=1).min()
    few = tracks.subset((tracks.frame != 4) | (tracks.point < 5))  # frame 4 sees five points
    posed, count = _pose_between(followed, moved, few, adjusted_points, points, K, GlobalBAConfig(), 3.0)
    assert count == len(between) - 1
    np.testing.assert_array_equal(posed[4], followed[4])


def _adjusted_scene(noise_px: float, **motion):
    """A scene adjusted from its true poses, the first two frames held: poses, points, tracks and the masks."""
    c2w, X, tracks = _scene(8, 120, seed=5, noise_px=noise_px, **motion)
    adjusted = np.ones(len(c2w), bool)
    adjusted[:2] = False
    refined, X1, _ = bundle_adjust(c2w, triangulate(c2w, tracks, K)[0], tracks, K, GlobalBAConfig(), adjusted)
    return refined, X1, tracks, adjusted, np.ones(len(c2w), bool)


def test_step_uncertainty_matches_the_dense_covariance():
    """The Schur complement, the sparse columns and the scale conditioning against the full system inverted densely."""
    c2w, X, tracks, adjusted, posed = _adjusted_scene(0.3)
    out = step_uncertainty(c2w, X, tracks, K, GlobalBAConfig(), adjusted, posed)
    w2c = invert_pose(c2w)
    P, r = reprojection(w2c, X, tracks, K)
    Jc, Jp = _jacobians(w2c, P, tracks, K)
    weights = 1.0 / (1.0 + (r**2).sum(1))
    free = np.nonzero(adjusted)[0]
    m = len(free)
    J = np.zeros((2 * len(r), 6 * m + 3 * tracks.n_points))
    for o, (k, p) in enumerate(zip(tracks.frame, tracks.point)):
        if adjusted[k]:
            s = int(np.searchsorted(free, k))
            J[2 * o : 2 * o + 2, 6 * s : 6 * s + 6] = Jc[o]
        J[2 * o : 2 * o + 2, 6 * m + 3 * p : 6 * m + 3 * p + 3] = Jp[o]
    H = J.T @ (np.repeat(weights, 2)[:, None] * J)
    cameras = np.linalg.inv(H)[: 6 * m, : 6 * m]
    scaling = np.zeros(6 * m)
    scaling.reshape(m, 6)[:, :3] = w2c[free, :3, 3]
    cameras -= np.outer(cameras @ scaling, scaling @ cameras) / (scaling @ cameras @ scaling)
    sigma = np.median(np.linalg.norm(r, axis=1)) / np.sqrt(2 * np.log(2))
    full = np.zeros((len(c2w), 6, len(c2w), 6))  # the held frames: no covariance
    for i, a in enumerate(free):
        for j, b in enumerate(free):
            full[a, :, b] = cameras[6 * i : 6 * i + 6, 6 * j : 6 * j + 6]
    for a in range(1, len(c2w) - 1):  # the held pair (0, 1) takes the next interval's value
        b = a + 1
        D = np.zeros((3, 6 * len(c2w)))  # the step's centre change in terms of every twist: -R_b^T rho_b + R_a^T rho_a
        D[:, 6 * b : 6 * b + 3] = -w2c[b, :3, :3].T
        D[:, 6 * a : 6 * a + 3] = w2c[a, :3, :3].T
        covariance = D @ full.reshape(6 * len(c2w), -1) @ D.T
        expected = sigma * np.sqrt(np.trace(covariance)) / np.linalg.norm(c2w[b, :3, 3] - c2w[a, :3, 3])
        np.testing.assert_allclose(out[a], expected, rtol=1e-5)
    assert out[0] == out[1] and out[-1] == out[-2]


def test_a_camera_that_turns_more_than_it_moves_has_less_certain_steps():
    walking = _adjusted_scene(0.3)
    turning = _adjusted_scene(0.3, step=(0.01, 0.0, 0.0), turn_deg=2.0)  # a twentieth of the walk's step
    config = GlobalBAConfig()
    walked = step_uncertainty(*walking[:3], K, config, *walking[3:])
    assert walked.max() < 0.2
    assert np.median(step_uncertainty(*turning[:3], K, config, *turning[3:])) > 4 * np.median(walked)


def _with_mismatches(tracks: PointTracks, every: int, jump_px: float) -> tuple[PointTracks, np.ndarray]:
    """Every ``every``-th track's last observation moved by ``jump_px`` (a corner that slipped onto another)."""
    uv = tracks.uv.copy()
    slipped = np.zeros(tracks.n_points, bool)
    slipped[::every] = True
    last = np.r_[tracks.point[1:] != tracks.point[:-1], True]
    uv[last & slipped[tracks.point]] += jump_px
    return PointTracks(tracks.point, tracks.frame, uv, tracks.n_points), slipped


def test_the_error_gate_widens_with_the_poses_error_and_still_drops_mismatches():
    """Exact poses keep the fixed 3 px gate; poses a few pixels off (hand-held footage) widen it, so that right
    tracks are not dropped for the poses' error, while a slipped corner still is."""
    c2w, _, tracks = _scene(10, 300, seed=7, noise_px=0.1)
    tracks, slipped = _with_mismatches(tracks, every=10, jump_px=40.0)
    config = GlobalBAConfig(min_parallax_deg=0.0, max_observations=100)
    gate = usable_tracks(c2w, tracks, K, config).gate
    assert gate == config.max_error_px

    rng = np.random.default_rng(8)
    off = c2w.copy()
    for k in range(len(off)):
        off[k, :3, :3] = so3_exp(rng.normal(0, np.radians(0.7), 3)) @ c2w[k, :3, :3]
    kept_fixed = usable_tracks(off, tracks, K, GlobalBAConfig(min_parallax_deg=0.0, error_gate_ratio=0.0)).tracks
    usable = usable_tracks(off, tracks, K, config)
    kept, gate = usable.tracks, usable.gate
    right = int((~slipped & (tracks.lengths() >= config.min_track)).sum())
    assert gate > config.max_error_px
    assert kept.n_points > 0.8 * right and kept_fixed.n_points < 0.4 * right, (kept.n_points, kept_fixed.n_points)
    assert not slipped[_original_points(tracks, kept)].any()


def _original_points(original: PointTracks, kept: PointTracks) -> np.ndarray:
    """The original point index of each track ``usable_tracks`` kept (it renumbers them), found by its first
    observation's frame and pixel."""
    index = {(int(f), *np.round(uv, 6)): int(p) for p, f, uv in zip(original.point, original.frame, original.uv)}
    first = np.r_[True, kept.point[1:] != kept.point[:-1]]
    return np.array([index[(int(f), *np.round(uv, 6))] for f, uv in zip(kept.frame[first], kept.uv[first])])


def test_corner_tracks_follow_a_known_shift(tmp_path):
    rng = np.random.default_rng(5)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (HEIGHT + 40, WIDTH + 40)).astype(np.float32), (0, 0), 1.5)
    shift = np.array([0.7, -0.4])
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(6):
        M = np.float32([[1, 0, -20 + shift[0] * k], [0, 1, -20 + shift[1] * k]])
        image = cv2.warpAffine(texture, M, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC)
        cv2.imwrite(str(folder / f"{k:03d}.png"), np.repeat(np.clip(image, 0, 255).astype(np.uint8)[..., None], 3, 2))
    frames = FrameOptions(max_side=0, fov=60.0).load(folder)
    tracks = track_corners(frames, GlobalBAConfig(corners=60))
    first = {p: uv for p, f, uv in zip(tracks.point, tracks.frame, tracks.uv) if f == 0}
    last = {p: uv for p, f, uv in zip(tracks.point, tracks.frame, tracks.uv) if f == 5}
    through = sorted(set(first) & set(last))
    assert len(through) >= 20
    moved = np.array([last[p] - first[p] for p in through])
    np.testing.assert_allclose(np.median(moved, axis=0), 5 * shift, atol=0.1)
    assert np.all(np.diff(tracks.point) >= 0)  # sorted by point, as the solver expects


def test_a_negative_corner_count_is_refused(tmp_path):
    from stages.common.errors import DpsrInputError
    from stages.track.run import TrackConfig, run

    with pytest.raises(DpsrInputError, match="corners"):
        run(
            TrackConfig(global_ba=GlobalBAConfig(corners=-1)),
            tmp_path,
            tmp_path / "track.h5",
            depth=tmp_path / "depth.h5",
        )
