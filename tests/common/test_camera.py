"""The one pinhole camera (stages/common/camera.py): numpy and torch agree, round trips hold, the Jacobian is right."""

import numpy as np
import torch

from stages.common.camera import backproject, in_front, pose_jacobian, project, projection_jacobian, twist_jacobian
from stages.common.geometry import Intrinsics, se3_exp

K = Intrinsics(200.0, 210.0, 161.0, 119.5)


def _pixels_and_depths(n: int = 100):
    rng = np.random.default_rng(5)
    return rng.uniform(0, 320, (n, 2)), rng.uniform(0.5, 20, n)


def test_project_backproject_round_trip():
    uv, depth = _pixels_and_depths()
    uv2, z = project(backproject(uv, depth, K), K)
    assert np.allclose(uv2, uv) and np.allclose(z, depth)


def test_numpy_and_torch_and_every_form_of_intrinsics_agree():
    uv, depth = _pixels_and_depths()
    points = backproject(uv, depth, K)
    as_tensor = torch.tensor(K.as_array())
    uv_torch, z_torch = project(torch.tensor(points), as_tensor)
    assert np.array_equal(uv_torch.numpy(), project(points, K)[0]) and np.array_equal(z_torch.numpy(), points[:, 2])
    assert np.array_equal(project(points, tuple(K.as_array()))[0], project(points, K)[0])
    assert np.array_equal(backproject(torch.tensor(uv), torch.tensor(depth), as_tensor).numpy(), points)
    assert np.array_equal(projection_jacobian(torch.tensor(points), as_tensor).numpy(), projection_jacobian(points, K))
    assert np.array_equal(twist_jacobian(torch.tensor(points)).numpy(), twist_jacobian(points))
    assert np.array_equal(pose_jacobian(torch.tensor(points), as_tensor).numpy(), pose_jacobian(points, K))


def test_points_behind_the_camera_are_finite_and_masked():
    uv, z = project(np.array([[0.0, 0.0, -1.0], [0.1, 0.2, 0.0], [0.0, 0.0, 2.0]]), K)
    assert np.isfinite(uv).all()
    assert in_front(z).tolist() == [False, False, True]
    points = torch.tensor([[0.3, -0.2, 0.0]], requires_grad=True)
    project(points, torch.tensor(K.as_array()))[0].sum().backward()
    assert torch.isfinite(points.grad).all()


def test_projection_jacobian_matches_autograd():
    uv, depth = _pixels_and_depths(20)
    points = torch.tensor(backproject(uv, depth, K), requires_grad=True)
    Kt = torch.tensor(K.as_array())
    numeric = torch.autograd.functional.jacobian(lambda p: project(p, Kt)[0], points)  # [20, 2, 20, 3]
    per_point = torch.stack([numeric[i, :, i, :] for i in range(20)])
    assert torch.allclose(projection_jacobian(points.detach(), Kt), per_point, atol=1e-10)


def test_twist_and_pose_jacobians_match_finite_differences():
    """A left twist moves camera points by ``exp(delta) P``; its pixel Jacobian is the closed form of the chain."""
    uv, depth = _pixels_and_depths(20)
    points = backproject(uv, depth, K)
    step = 1e-6
    for i in range(6):
        delta = np.zeros(6)
        delta[i] = step
        moved = points @ se3_exp(delta)[:3, :3].T + se3_exp(delta)[:3, 3]
        back = points @ se3_exp(-delta)[:3, :3].T + se3_exp(-delta)[:3, 3]
        assert np.allclose((moved - back) / (2 * step), twist_jacobian(points)[..., i], atol=1e-6)
        numeric = (project(moved, K)[0] - project(back, K)[0]) / (2 * step)
        assert np.allclose(numeric, pose_jacobian(points, K)[..., i], rtol=1e-5, atol=1e-4)
    assert np.allclose(pose_jacobian(points, K), projection_jacobian(points, K) @ twist_jacobian(points), atol=1e-9)


def test_batched_shapes():
    points = np.random.default_rng(1).uniform(0.5, 2, (4, 5, 3))
    uv, z = project(points, K)
    assert uv.shape == (4, 5, 2) and z.shape == (4, 5)
    assert projection_jacobian(points, K).shape == (4, 5, 2, 3)
    assert twist_jacobian(points).shape == (4, 5, 3, 6) and pose_jacobian(points, K).shape == (4, 5, 2, 6)
    assert backproject(uv, z, K).shape == (4, 5, 3)
