"""The FBA solver: analytic Jacobian against finite differences, and LM recovering a known pose."""

import numpy as np
import torch

from stages.common.geometry import se3_exp as se3_exp_np
from stages.common.lie_torch import se3_exp
from stages.track.fba import (
    LMConfig,
    align,
    normal_equations,
    prepare,
    residuals_and_jacobian,
    sample,
)
from stages.track.features import ImagePyramid


def test_torch_se3_matches_numpy_reference():
    xi = torch.tensor([[0.3, -0.2, 0.1, 0.4, -0.7, 0.2], [1e-9, 0, 0, 1e-10, 0, 0]], dtype=torch.float64)
    assert np.allclose(se3_exp(xi).numpy(), se3_exp_np(xi.numpy()), atol=1e-12)


def linear_level(d=4, h=30, w=40):
    """Features linear in the pixel coordinates: there central differences and bilinear lookups are exact,
    so the test checks the analytic projection x SE(3) chain alone."""
    from stages.track.features import Level

    g = torch.Generator().manual_seed(0)
    A = torch.randn(d, 3, generator=g, dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    f = (A[:, :1, None] * u + A[:, 1:2, None] * v + A[:, 2:, None])[None]
    return Level(f, torch.ones(1, 1, h, w, dtype=torch.float64), 4)


def test_analytic_jacobian_matches_finite_differences():
    level = linear_level()
    K = torch.tensor([50.0, 50.0, 80.0, 60.0], dtype=torch.float64)
    size = (160, 120)
    rng = np.random.default_rng(0)
    uv = rng.uniform(30, 100, (20, 2))
    z = rng.uniform(2, 4, 20)
    points = torch.tensor(np.c_[(uv[:, 0] - 80) / 50 * z, (uv[:, 1] - 60) / 50 * z, z])
    ref = torch.zeros(20, 4, dtype=torch.float64)
    T = se3_exp(torch.tensor([0.05, -0.02, 0.03, 0.01, 0.02, -0.01], dtype=torch.float64))
    prepared = prepare([level])[0]
    r0, J, _, valid = residuals_and_jacobian(T, points, ref, prepared, K, size)
    assert valid.all()
    eps = 1e-6
    numeric = torch.zeros_like(J)
    for k in range(6):
        step = torch.zeros(6, dtype=torch.float64)
        step[k] = eps
        rp = residuals_and_jacobian(se3_exp(step) @ T, points, ref, prepared, K, size)[0]
        rm = residuals_and_jacobian(se3_exp(-step) @ T, points, ref, prepared, K, size)[0]
        numeric[..., k] = (rp - rm) / (2 * eps)
    rel = (numeric - J).norm() / numeric.norm()
    assert rel < 1e-5, float(rel)


def test_lm_recovers_a_known_pose_from_a_perturbed_start(tiny_scene):
    from stages.common.camera import backproject
    from stages.common.datasets import load_ground_truth
    from stages.common.frames import load_frames
    from stages.common.geometry import invert_pose, pixel_centres

    frames = load_frames(tiny_scene)
    gt = load_ground_truth(tiny_scene)
    a, b = 3, 4
    pyr = ImagePyramid()
    img = lambda k: torch.from_numpy(frames.read_float(k)).permute(2, 0, 1)[None].double()  # noqa: E731
    la, lb = pyr(img(a)), pyr(img(b))
    depth = gt.depth_m(a)
    rng = np.random.default_rng(1)
    ys, xs = rng.integers(4, 68, 400), rng.integers(4, 92, 400)
    uv = pixel_centres(96, 72)[ys, xs]
    K = frames.intrinsics
    points = torch.tensor(backproject(uv, depth[ys, xs], K))
    Kt = torch.tensor(K.as_array())
    uvt = torch.tensor(uv)
    refs = [sample(level.features[0], uvt, 96, 72) for level in la]
    confs = [torch.ones(400, dtype=torch.float64)] * 3
    T_true = torch.tensor(invert_pose(gt.c2w[b]) @ gt.c2w[a])
    # 5 degrees of rotation error and a 10 % (of the median depth) translation error.
    axis = np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
    noise = np.r_[
        np.array([0.1, -0.05, 0.05]) / np.linalg.norm([0.1, -0.05, 0.05]) * 0.1 * np.median(depth), axis * np.deg2rad(5)
    ]
    T0 = se3_exp(torch.tensor(noise)) @ T_true
    result = align(points, refs, confs, prepare(lb), Kt, (96, 72), T0, LMConfig())
    err = torch.linalg.inv(T_true) @ result.T
    rot_err = np.degrees(np.arccos(np.clip((np.trace(err[:3, :3].numpy()) - 1) / 2, -1, 1)))
    trans_err = float(err[:3, 3].norm()) / np.median(depth)
    assert result.cost < result.initial_cost
    assert rot_err < 0.5 and trans_err < 0.02, (rot_err, trans_err)


def test_factored_normal_equations_match_the_full_jacobian():
    """The solver's H and g, built from the Jacobian's two factors, equal those of the full Jacobian."""
    rng = torch.Generator().manual_seed(0)
    J_uv, J_geo = (
        torch.randn(50, 8, 2, generator=rng, dtype=torch.float64),
        torch.randn(50, 2, 6, generator=rng, dtype=torch.float64),
    )
    r, weight = (
        torch.randn(50, 8, generator=rng, dtype=torch.float64),
        torch.rand(50, generator=rng, dtype=torch.float64),
    )
    J = J_uv @ J_geo
    H, g = normal_equations(weight, r, J_uv, J_geo)
    torch.testing.assert_close(H, torch.einsum("n,ndi,ndj->ij", weight, J, J))
    torch.testing.assert_close(g, torch.einsum("n,ndi,nd->i", weight, J, r))
