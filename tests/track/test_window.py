"""Windowed bundle adjustment: analytic Jacobians against finite differences, and perturbed keyframe poses and
compressed depths brought closer to the truth on a synthetic walk."""

import numpy as np
import torch

from stages.common.geometry import invert_pose, pixel_centres, so3_log
from stages.common.lie_torch import se3_exp
from stages.track.config import WindowConfig
from stages.track.fba import prepare, sample, select_points
from stages.track.features import load_unet
from stages.track.window import WindowFrame, _normal_equations, _observe, bundle_adjust

from .test_fba import linear_level


def _linear_window(n=3):
    """Keyframes that see the same linear feature field (exact central differences and bilinear lookups)."""
    rng = np.random.default_rng(0)
    maps = prepare([linear_level()])
    frames = []
    for k in range(n):
        uv = rng.uniform(40, 120, (15, 2)) * [1.0, 0.75]
        rays = torch.tensor(np.c_[(uv[:, 0] - 80) / 50, (uv[:, 1] - 60) / 50, np.ones(15)])
        eta = torch.tensor(-np.log(rng.uniform(2, 4, 15)))
        w2c = se3_exp(
            torch.tensor([0.02 * k, -0.01 * k, 0.02 * k, 0.004 * k, -0.006 * k, 0.003 * k], dtype=torch.float64)
        ).numpy()
        frames.append(
            WindowFrame(
                k,
                w2c,
                rays,
                eta,
                [torch.zeros(15, 4, dtype=torch.float64)],
                [torch.ones(15, dtype=torch.float64)],
                maps,
            )
        )
    return frames


def test_window_jacobians_match_finite_differences():
    window = _linear_window()
    K = torch.tensor([50.0, 50.0, 80.0, 60.0], dtype=torch.float64)
    T = [torch.tensor(f.w2c) for f in window]
    eta = [f.eta for f in window]
    eps = 1e-6
    for h, t in ((2, 0), (0, 2), (1, 2)):
        o = _observe(window, [h], t, T, eta, 0, K, (160, 120))
        inside = o.w > 0  # points that land outside the image see border values, with no gradient
        assert inside.float().mean() > 0.8
        for k_moved, J in ((h, o.J_h), (t, o.J_t)):
            numeric = torch.zeros_like(J)
            for k in range(6):
                step = torch.zeros(6, dtype=torch.float64)
                step[k] = eps
                moved = [list(T), list(T)]
                moved[0][k_moved], moved[1][k_moved] = se3_exp(step) @ T[k_moved], se3_exp(-step) @ T[k_moved]
                plus, minus = (_observe(window, [h], t, m, eta, 0, K, (160, 120)).r for m in moved)
                numeric[..., k] = (plus - minus) / (2 * eps)
            assert ((numeric[inside] - J[inside]).norm() / numeric[inside].norm()) < 1e-5
        plus, minus = (
            _observe(window, [h], t, T, [e + d if k == h else e for k, e in enumerate(eta)], 0, K, (160, 120)).r
            for d in (eps, -eps)
        )
        numeric = (plus - minus) / (2 * eps)
        assert ((numeric[inside] - o.J_eta[inside]).norm() / numeric[inside].norm()) < 1e-5


def test_bundle_adjustment_recovers_poses_and_the_prior_compression(tiny_scene):
    """Four keyframes of a synthetic walk, the first two fixed at the truth: the other two start 0.6 degrees and
    4 cm off (the walk is 3 m). Every keyframe's depths are the truth compressed as a multi-view prior
    compresses them (log inverse depth about its median times 0.8), one keyframe's also 10 % too near, plus 2 %
    per-point noise. The adjustment must bring the free poses closer to the truth, find the compression
    (``gamma`` near 1 / 0.8) and make the depths better."""
    from stages.common.datasets import load_ground_truth
    from stages.common.frames import load_frames

    frames = load_frames(tiny_scene)
    gt = load_ground_truth(tiny_scene)
    K = frames.intrinsics
    features = load_unet().double()
    rng = np.random.default_rng(0)
    keys = [2, 4, 6, 8]
    window, truth = [], []
    for n, k in enumerate(keys):
        with torch.no_grad():
            levels = features(torch.from_numpy(frames.read_float(k)).permute(2, 0, 1)[None].double())
        ys, xs = select_points(frames.read_float(k), np.ones((72, 96), bool), 300).T
        uv = pixel_centres(96, 72)[ys, xs]
        uvt = torch.tensor(uv)
        rays = torch.tensor(np.c_[(uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy, np.ones(len(ys))])
        eta = -np.log(gt.depth_m(k)[ys, xs].astype(np.float64))
        truth.append(eta)
        compressed = (
            np.median(eta) + 0.8 * (eta - np.median(eta)) + (0.1 if n == 3 else 0.0) + rng.normal(0, 0.02, len(ys))
        )
        w2c = invert_pose(gt.c2w[k])
        if n >= 2:
            w2c = se3_exp(torch.tensor([0.025, -0.015, 0.025, 0.006, -0.008, 0.004], dtype=torch.float64)).numpy() @ w2c
        window.append(
            WindowFrame(
                k,
                w2c,
                rays,
                torch.tensor(compressed),
                [sample(level.features[0], uvt, 96, 72) for level in levels],
                [sample(level.confidence[0], uvt, 96, 72)[:, 0] for level in levels],
                prepare(levels),
            )
        )

    def pose_errors():
        return [
            (
                np.degrees(np.linalg.norm(so3_log((f.w2c @ gt.c2w[k])[:3, :3]))),
                np.linalg.norm((f.w2c @ gt.c2w[k])[:3, 3]),
            )
            for f, k in zip(window[2:], keys[2:])
        ]

    def depth_error():
        return float(np.median(np.concatenate([np.abs(f.eta.numpy() - e) for f, e in zip(window, truth)])))

    poses_before, depth_before = pose_errors(), depth_error()
    fixed = [f.w2c.copy() for f in window[:2]]
    median_depths = [float(np.median(np.exp(-f.eta.numpy()))) for f in window]
    stepped, gamma = bundle_adjust(
        window,
        torch.tensor(K.as_array()),
        (96, 72),
        WindowConfig(keyframes=4, iterations=20, tolerance=1e-6),
        median_depths,
    )
    assert stepped
    poses_after, depth_after = pose_errors(), depth_error()
    for (rot0, trans0), (rot1, trans1) in zip(poses_before, poses_after):
        assert rot1 < 0.7 * rot0 and trans1 < 0.85 * trans0, (poses_before, poses_after)
    assert 1.1 < gamma < 1.4, gamma
    assert depth_after < 0.8 * depth_before, (depth_before, depth_after)
    assert all(np.array_equal(f.w2c, w) for f, w in zip(window[:2], fixed))


def test_stacked_hosts_match_one_host_at_a_time():
    """One lookup for several hosts gives each host's rows as its own observation does."""
    window = _linear_window(4)
    K = torch.tensor([50.0, 50.0, 80.0, 60.0], dtype=torch.float64)
    T = [torch.tensor(f.w2c) for f in window]
    eta = [f.eta for f in window]
    stacked = _observe(window, [0, 1, 3], 2, T, eta, 0, K, (160, 120))
    for h, first, end in stacked.hosts:
        single = _observe(window, [h], 2, T, eta, 0, K, (160, 120))
        for name in ("r", "J_h", "J_t", "J_eta", "w"):
            torch.testing.assert_close(getattr(stacked, name)[first:end], getattr(single, name))


def test_normal_equations_match_the_dense_jacobian():
    """The window's normal equations, built from every row's factors at once, equal ``J^T W J`` and ``J^T W r``
    from each observation's full Jacobians placed column by column (two free keyframes, as in the tracker)."""
    window = _linear_window(4)
    K = torch.tensor([50.0, 50.0, 80.0, 60.0], dtype=torch.float64)
    T = [torch.tensor(f.w2c) for f in window]
    eta = [f.eta for f in window]
    slot = {2: 0, 3: 6}
    n_pose, n = 12, 12 + 4 + 1
    centred = [e - e.median() for e in eta]
    c2 = 0.3**2
    obs = [
        _observe(window, [h for h in range(4) if h != t and (h in slot or t in slot)], t, T, eta, 0, K, (160, 120))
        for t in range(4)
    ]
    H, g = _normal_equations(obs, n, n_pose, slot, centred, c2)
    norm = sum(float(o.w.sum()) for o in obs)
    H_ref, g_ref = torch.zeros(n, n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    for o in obs:
        J = torch.zeros(*o.r.shape, n, dtype=torch.float64)
        if o.target in slot:
            J[..., slot[o.target] : slot[o.target] + 6] = o.J_t
        for h, first, end in o.hosts:
            if h in slot:
                J[first:end, :, slot[h] : slot[h] + 6] = o.J_h[first:end]
            J[first:end, :, n_pose + h] = o.J_eta[first:end]
            J[first:end, :, n - 1] = o.J_eta[first:end] * centred[h][:, None]
        w = o.w / (1 + o.s / c2) / norm
        H_ref += torch.einsum("n,nda,ndb->ab", w, J, J)
        g_ref += torch.einsum("n,nda,nd->a", w, J, o.r)
    assert H_ref.abs().max() > 0 and g_ref.abs().max() > 0
    torch.testing.assert_close(H, H_ref, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-14)
