"""Two-view inverse depth along rays: exact on clean flow, nearly unbiased on noisy flow of distant points."""

import numpy as np

from stages.common.flow import inverse_depth_along_rays, normalised_rays
from stages.common.geometry import Intrinsics, so3_exp


def _scene(rng: np.random.Generator, n: int, depth_range: tuple[float, float]):
    K = Intrinsics(fx=100.0, fy=100.0, cx=80.0, cy=60.0)
    uv = rng.uniform([10.0, 10.0], [150.0, 110.0], size=(n, 2)).astype(np.float32)
    rays = normalised_rays(uv, K)
    depth = rng.uniform(*depth_range, size=n)
    R = so3_exp(np.array([0.01, -0.02, 0.005]))
    t = np.array([0.05, 0.0, 0.2])
    points_b = (rays * depth[:, None]) @ R.T + t
    target = np.stack([K.fx * points_b[:, 0] / points_b[:, 2] + K.cx, K.fy * points_b[:, 1] / points_b[:, 2] + K.cy], -1)
    return K, rays, target, depth, R, t


def test_exact_on_clean_flow_and_signed_beyond_infinity():
    rng = np.random.default_rng(0)
    K, rays, target, depth, R, t = _scene(rng, 200, (1.0, 20.0))
    w, error = inverse_depth_along_rays(rays, target, K, R, t)
    np.testing.assert_allclose(w, 1.0 / depth, rtol=1e-3, atol=1e-5)
    assert error.max() < 1e-2
    # A point at infinity has zero inverse depth; flow that falls short of it (the wrong way along the epipolar
    # line) gives a negative one, with a small reprojection error, rather than an invalid depth.
    at_infinity = rays @ R.T
    uv_inf = np.stack([K.fx * at_infinity[:, 0] / at_infinity[:, 2] + K.cx, K.fy * at_infinity[:, 1] / at_infinity[:, 2] + K.cy], -1)
    w_inf, _ = inverse_depth_along_rays(rays, uv_inf, K, R, t)
    assert np.abs(w_inf).max() < 1e-4
    beyond = uv_inf - 0.5 * (target - uv_inf) / np.linalg.norm(target - uv_inf, axis=1, keepdims=True)
    w_beyond, error_beyond = inverse_depth_along_rays(rays, beyond, K, R, t)
    assert (w_beyond < 0).all() and np.median(error_beyond) < 0.1


def test_distant_points_stay_distant_under_isotropic_flow_noise():
    """Noise across the epipolar line must not pull distant points nearer. Solving for depth instead put the
    median 3.6 times too near here; this solution is within a few percent (the noise tilts the epipolar line)."""
    rng = np.random.default_rng(1)
    K, rays, target, depth, R, t = _scene(rng, 20000, (30.0, 40.0))  # about 0.5-0.7 px of parallax
    noisy = target + rng.normal(0.0, 0.5, size=target.shape)
    w, _ = inverse_depth_along_rays(rays, noisy, K, R, t)
    assert abs(np.median(w * depth) - 1.0) < 0.06
