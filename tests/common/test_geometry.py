import cv2
import numpy as np
import pycolmap
import pytest

from stages.common.camera import project
from stages.common.datasets import read_tum_trajectory, rigid3d_to_c2w, write_tum_trajectory
from stages.common.geometry import (
    Intrinsics,
    blend_poses,
    c2w_to_cam_from_world,
    cam_from_world_to_c2w,
    invert_pose,
    opencv_to_opengl,
    opengl_to_opencv,
    pose_from_tum,
    pose_to_tum,
    quat_to_rotmat,
    rotmat_to_quat,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
    vector_norm,
)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xi = np.concatenate([rng.normal(0, 3, (n, 3)), rng.normal(0, 1.2, (n, 3))], 1)
    return se3_exp(xi)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-4, 0.3, 2.0, np.pi - 1e-5, np.pi - 1e-2])
def test_so3_round_trip_across_angles(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w = axis * angle
    R = so3_exp(w)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(so3_log(R), w, atol=1e-7)


def test_so3_exp_matches_opencv_rodrigues():
    w = np.array([0.4, -1.1, 0.25])
    assert np.allclose(so3_exp(w), cv2.Rodrigues(w)[0], atol=1e-12)


def test_se3_round_trip_and_inverse():
    T = random_poses(50)
    assert np.allclose(se3_exp(se3_log(T)), T, atol=1e-9)
    assert np.allclose(T @ invert_pose(T), np.eye(4), atol=1e-9)
    small = np.array([1e-9, -2e-9, 3e-9, 1e-10, 2e-10, -1e-10])
    assert np.allclose(se3_log(se3_exp(small)), small, atol=1e-15)


def test_blend_poses_runs_along_the_rotation_geodesic_and_the_translation_line():
    A, B = random_poses(2, seed=3)
    assert np.allclose(blend_poses(A, B, 0.0), A, atol=1e-12)
    assert np.allclose(blend_poses(A, B, 1.0), B, atol=1e-9)
    halfway = blend_poses(A, B, 0.5)
    relative = so3_log(A[:3, :3].T @ B[:3, :3])
    assert np.allclose(so3_log(A[:3, :3].T @ halfway[:3, :3]), relative / 2, atol=1e-9)
    assert np.allclose(halfway[:3, 3], (A[:3, 3] + B[:3, 3]) / 2)
    assert np.allclose(halfway[3], [0, 0, 0, 1])


def test_quaternion_round_trip_covers_every_branch():
    R = random_poses(200, seed=1)[:, :3, :3]
    R = np.concatenate([R, np.diag([1.0, -1, -1])[None], np.diag([-1.0, 1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    q = rotmat_to_quat(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1)
    assert np.allclose(quat_to_rotmat(q), R, atol=1e-9)


def test_tum_round_trip_through_a_file(tmp_path):
    T = random_poses(20, seed=2)
    assert np.allclose(pose_from_tum(pose_to_tum(T)[:, :3], pose_to_tum(T)[:, 3:]), T, atol=1e-12)
    stamps = 1311868169.0 + np.arange(20) * 0.1
    write_tum_trajectory(tmp_path / "traj.txt", stamps, T)
    t2, T2 = read_tum_trajectory(tmp_path / "traj.txt")
    assert np.allclose(t2, stamps, atol=1e-6)
    assert np.allclose(T2, T, atol=1e-7)


def test_tum_quaternion_order_is_xyzw():
    # 90 degrees about z: qz = qw = sqrt(1/2).
    T = pose_from_tum(np.zeros(3), np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]))
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_opengl_round_trip_and_axes():
    T = random_poses(10, seed=3)
    assert np.allclose(opengl_to_opencv(opencv_to_opengl(T)), T)
    gl = opencv_to_opengl(T)
    # The OpenCV camera looks along +z; OpenGL's along -z; both share x right.
    assert np.allclose(gl[:, :3, 2], -T[:, :3, 2])
    assert np.allclose(gl[:, :3, 1], -T[:, :3, 1])
    assert np.allclose(gl[:, :3, 0], T[:, :3, 0])


def test_colmap_round_trip_through_pycolmap_rigid3d():
    T = random_poses(10, seed=4)
    point_world = np.array([0.3, -1.0, 2.5])
    for c2w in T:
        cfw = c2w_to_cam_from_world(c2w)
        rigid = pycolmap.Rigid3d(cfw)
        assert np.allclose(rigid3d_to_c2w(rigid), c2w, atol=1e-9)
        assert np.allclose(cam_from_world_to_c2w(cfw), c2w, atol=1e-12)
        # COLMAP's own transform of a world point agrees with ours.
        assert np.allclose(rigid * point_world, transform_points(invert_pose(c2w), point_world), atol=1e-9)


def test_intrinsics_scale_exactly_under_resize():
    """A bright block's centroid (continuous coordinates, pixel centres at +0.5) scales with the image."""
    img = np.zeros((240, 320), np.float32)
    img[100:110, 200:212] = 1.0  # centroid at (206.0, 105.0) in continuous coordinates
    small = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
    v, u = np.indices(small.shape)
    cu = ((u + 0.5) * small).sum() / small.sum()
    cv_ = ((v + 0.5) * small).sum() / small.sum()
    assert np.allclose([cu, cv_], [103.0, 52.5], atol=1e-4)
    K = Intrinsics(300, 300, 160, 120)
    point = np.array([[0.4, -0.2, 2.0]])
    assert np.allclose(project(point, K.scaled(0.5))[0], project(point, K)[0] * 0.5)
    assert Intrinsics.from_fov(320, 240, 90).fx == pytest.approx(160.0)


@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-3, 0.1, 2.0])
def test_torch_se3_exp_of_one_twist_matches_the_batched_path_and_numpy(scale):
    """One twist without a gradient (each LM step, computed on the host) gives the batched torch path's values to
    rounding, and numpy's; with a gradient (training) it takes the torch path, and gradients flow."""
    import torch

    from stages.common.lie_torch import se3_exp as se3_exp_torch

    rng = np.random.default_rng(3)
    for _ in range(20):
        xi = rng.normal(0, 1, 6) * scale
        for dtype, tolerance in ((torch.float32, 1e-6), (torch.float64, 1e-14)):
            t = torch.tensor(xi, dtype=dtype)
            one = se3_exp_torch(t)
            assert one.dtype == dtype
            torch.testing.assert_close(one, se3_exp_torch(t[None])[0], rtol=0, atol=tolerance * max(1.0, scale))
            with_grad = t.clone().requires_grad_(True)
            # Same formulas; only the matmul kernel for [3, 3] against [1, 3, 3] may differ, by an ulp on some CPUs.
            torch.testing.assert_close(
                se3_exp_torch(with_grad).detach(), se3_exp_torch(t[None])[0], rtol=0, atol=tolerance * max(1.0, scale)
            )
        np.testing.assert_allclose(se3_exp_torch(torch.tensor(xi)).numpy(), se3_exp(xi), atol=1e-12)
    t = torch.tensor(rng.normal(0, 1, 6) * scale, requires_grad=True)
    se3_exp_torch(t).sum().backward()
    assert torch.isfinite(t.grad).all()


def test_so3_log_and_quaternions_of_a_batch_equal_those_of_each_matrix():
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [[0.0, 1e-7, 5e-5], rng.uniform(1e-3, 3.0, 31), np.pi - np.array([0, 1e-6, 1e-4, 5e-4, 2e-3, 1e-2])]
    )
    R = so3_exp(axes * angles[:, None])
    batch_log, batch_quat = so3_log(R), rotmat_to_quat(R)
    for k in range(len(R)):
        assert np.array_equal(batch_log[k], so3_log(R[k])) and np.array_equal(batch_quat[k], rotmat_to_quat(R[k]))
    assert np.allclose(so3_exp(batch_log), R, atol=1e-9)  # the log round-trips, near pi included
    assert np.allclose(quat_to_rotmat(batch_quat), R, atol=1e-9)


def test_vector_norm_is_numpys_norm_over_the_last_axis():
    rng = np.random.default_rng(0)
    for shape in [(7, 2), (5, 4, 3), (9, 1)]:
        v = rng.normal(size=shape).astype(np.float32)
        np.testing.assert_array_equal(vector_norm(v), np.linalg.norm(v, axis=-1))
