"""Cameras, SE(3)/SO(3) and pose-format conversions, in numpy float64.

Conventions (also in docs/conventions.md):

* A pose is a camera-to-world 4x4 matrix ``c2w`` in OpenCV camera axes: x right, y down, z forward.
* Intrinsics are ``fx, fy, cx, cy`` in pixels, with continuous pixel coordinates in which the centre of
  the top-left pixel is (0.5, 0.5), as in COLMAP. Resizing an image by ``s`` therefore scales all four
  numbers by ``s`` exactly.
* Depth is z-depth (distance along the optical axis), not distance along the ray.
* Twists are ``xi = (rho, omega)``: translation part first, rotation part second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_SMALL_ANGLE = 1e-8
# OpenCV (x right, y down, z forward) <-> OpenGL/nerfstudio (x right, y up, z backward): flip y and z.
_CV_GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (continuous coordinates, pixel centres at +0.5)."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> Intrinsics:
        """Square pixels and a centred principal point from a horizontal field of view."""
        if not 1.0 < fov_x_deg < 179.0:
            raise ValueError(f"horizontal field of view must be in (1, 179) degrees, got {fov_x_deg}")
        f = float(0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2))
        return cls(f, f, width / 2, height / 2)

    def scaled(self, sx: float, sy: float | None = None) -> Intrinsics:
        """Intrinsics of the image resized by ``sx`` horizontally and ``sy`` (default ``sx``) vertically."""
        sy = sx if sy is None else sy
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def matrix(self) -> np.ndarray:
        """The 3x3 calibration matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def as_array(self) -> np.ndarray:
        """``[fx, fy, cx, cy]`` as float64."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)

    def __str__(self) -> str:
        return f"fx={self.fx:.2f} fy={self.fy:.2f} cx={self.cx:.2f} cy={self.cy:.2f} px"


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices of 3-vectors, ``[..., 3] -> [..., 3, 3]``."""
    w = np.asarray(w, dtype=np.float64)
    W = np.zeros(w.shape + (3,))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return W


def _exp_coefficients(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``hat(w)`` and the coefficients ``sin(t)/t``, ``(1-cos(t))/t^2``, ``(t-sin(t))/t^3`` of rotation vectors
    ``w [..., 3]`` (t = |w|), shaped to scale ``[..., 3, 3]`` matrices; Taylor-expanded near zero."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    sin = np.sin(safe)
    a = np.where(small, 1 - theta**2 / 6, sin / safe)
    b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(safe)) / safe**2)
    c = np.where(small, 1 / 6 - theta**2 / 120, (safe - sin) / safe**3)
    return hat(w), a, b, c


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, ``[..., 3] -> [..., 3, 3]``, with a Taylor expansion near zero."""
    W, a, b, _ = _exp_coefficients(np.asarray(w, dtype=np.float64))
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_exp`, ``[..., 3, 3] -> [..., 3]``, stable near 0 and near pi."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    cos = np.clip((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    small, near_pi = theta < 1e-4, np.pi - theta < 1e-3
    general = ~small & ~near_pi
    out = np.empty((R.shape[0], 3))
    out[small] = (0.5 * (1 + theta[small] ** 2 / 6))[:, None] * vee[small]
    out[general] = (theta[general] / (2 * np.sin(theta[general])))[:, None] * vee[general]
    pi = np.nonzero(near_pi & ~small)[0]
    if len(pi):
        # Near pi the antisymmetric part vanishes; read the axis off the symmetric part instead.
        # Symmetric part: cos(theta) I + (1 - cos(theta)) a a^T.
        Rp, cp = R[pi], cos[pi][:, None, None]
        B = ((Rp + Rp.transpose(0, 2, 1)) / 2 - cp * np.eye(3)) / (1 - cp)
        diag = np.diagonal(B, axis1=1, axis2=2)
        k = np.argmax(diag, axis=1)
        rows = np.arange(len(pi))
        axis = B[rows, :, k] / np.sqrt(np.maximum(diag[rows, k], _SMALL_ANGLE))[:, None]
        axis *= np.where(np.einsum("ni,ni->n", axis, vee[pi]) < 0, -1.0, 1.0)[:, None]
        out[pi] = theta[pi][:, None] * axis / np.linalg.norm(axis, axis=1, keepdims=True)
    return out.reshape(*batch, 3)


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    W, _, b, c = _exp_coefficients(w)
    return np.eye(3) + b * W + c * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map of twists ``(rho, omega)``, ``[..., 6] -> [..., 4, 4]``."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, w = xi[..., :3], xi[..., 3:]
    W, a, b, c = _exp_coefficients(w)
    WW = W @ W
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = np.eye(3) + a * W + b * WW
    T[..., :3, 3] = ((np.eye(3) + b * W + c * WW) @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`se3_exp`, ``[..., 4, 4] -> [..., 6]``."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    rho = np.linalg.solve(_so3_left_jacobian(w), T[..., :3, 3:4])[..., 0]
    return np.concatenate([rho, w], -1)


def motion(T: np.ndarray) -> tuple[float, float]:
    """Size of a relative pose: translation (scene units) and rotation angle (degrees)."""
    return float(np.linalg.norm(T[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(T[:3, :3]))))


def blend_poses(A: np.ndarray, B: np.ndarray, share: float) -> np.ndarray:
    """The pose ``share`` of the way from 4x4 pose ``A`` to ``B``: the rotation along the geodesic, the
    translation on the straight line (``A`` at 0, ``B`` at 1)."""
    out = np.array(A, dtype=np.float64)
    out[:3, :3] = A[:3, :3] @ so3_exp(share * so3_log(A[:3, :3].T @ B[:3, :3]))
    out[:3, 3] = (1 - share) * A[:3, 3] + share * B[:3, 3]
    return out


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Poses ``[..., 4, 4]`` with each rotation projected onto SO(3) (the nearest rotation, by SVD), so that
    long chains of products and float32 round trips stay rigid."""
    out = np.array(T, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[..., :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    out[..., :3, :3] = u @ vt
    return out


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]`` without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -(np.swapaxes(R, -1, -2) @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points ``[..., 3]``."""
    return points @ T[:3, :3].T + T[:3, 3]


def quat_to_rotmat(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(qx, qy, qz, qw)`` (normalised here) to rotation matrices."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices to unit quaternions ``(qx, qy, qz, qw)`` with ``qw >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = d0 + d1 + d2
    # Branch on the largest diagonal term so that the square root never sees a tiny number.
    cases = [
        tr > 0,
        (tr <= 0) & (d0 > d1) & (d0 > d2),
        (tr <= 0) & ~((d0 > d1) & (d0 > d2)) & (d1 > d2),
    ]
    cases.append(~(cases[0] | cases[1] | cases[2]))
    q = np.empty((m.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):  # each case is computed for every row, kept where it holds
        s = 2 * np.sqrt(tr + 1)
        q = np.where(
            cases[0][:, None],
            np.stack(
                [(m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 1, 0] - m[:, 0, 1]) / s, s / 4], -1
            ),
            q,
        )
        s = 2 * np.sqrt(1 + d0 - d1 - d2)
        q = np.where(
            cases[1][:, None],
            np.stack(
                [s / 4, (m[:, 0, 1] + m[:, 1, 0]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s, (m[:, 2, 1] - m[:, 1, 2]) / s], -1
            ),
            q,
        )
        s = 2 * np.sqrt(1 + d1 - d0 - d2)
        q = np.where(
            cases[2][:, None],
            np.stack(
                [(m[:, 0, 1] + m[:, 1, 0]) / s, s / 4, (m[:, 1, 2] + m[:, 2, 1]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s], -1
            ),
            q,
        )
        s = 2 * np.sqrt(1 + d2 - d0 - d1)
        q = np.where(
            cases[3][:, None],
            np.stack(
                [(m[:, 0, 2] + m[:, 2, 0]) / s, (m[:, 1, 2] + m[:, 2, 1]) / s, s / 4, (m[:, 1, 0] - m[:, 0, 1]) / s], -1
            ),
            q,
        )
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(*batch, 4)


def pose_from_tum(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """TUM ``tx ty tz qx qy qz qw`` (camera-to-world) to c2w 4x4."""
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(t.shape[:-1] + (4, 4))
    T[..., :3, :3] = quat_to_rotmat(q_xyzw)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_to_tum(c2w: np.ndarray) -> np.ndarray:
    """c2w 4x4 to TUM ``[..., 7]`` rows ``tx ty tz qx qy qz qw``."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return np.concatenate([c2w[..., :3, 3], rotmat_to_quat(c2w[..., :3, :3])], -1)


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """c2w in OpenCV camera axes to OpenGL/nerfstudio axes (y up, z backward). Its own inverse."""
    return np.asarray(c2w, dtype=np.float64) @ _CV_GL_FLIP


opengl_to_opencv = opencv_to_opengl


def c2w_to_cam_from_world(c2w: np.ndarray) -> np.ndarray:
    """c2w to COLMAP's ``cam_from_world`` as a 3x4 ``[R | t]`` (world point -> camera point)."""
    return invert_pose(c2w)[..., :3, :]


def cam_from_world_to_c2w(cam_from_world: np.ndarray) -> np.ndarray:
    """COLMAP's ``cam_from_world`` 3x4 (or 4x4) to c2w 4x4. COLMAP uses OpenCV axes too."""
    m = np.asarray(cam_from_world, dtype=np.float64)
    T = np.zeros(m.shape[:-2] + (4, 4))
    T[..., :3, :] = m[..., :3, :]
    T[..., 3, 3] = 1.0
    return invert_pose(T)


def vector_norm(v: np.ndarray) -> np.ndarray:
    """Euclidean length over the last axis: ``np.linalg.norm(v, axis=-1)`` value for value, without its slow reduction
    over a short axis (several times faster on per-pixel 2-vectors)."""
    return np.sqrt(sum(v[..., k] ** 2 for k in range(v.shape[-1])))


def pixel_centres(width: int, height: int) -> np.ndarray:
    """Continuous coordinates of every pixel centre, ``[H, W, 2]`` as (u, v)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([u, v], -1)


@dataclass(frozen=True)
class Calibration:
    """A camera as a calibration file describes it: image size, pinhole intrinsics and OpenCV distortion.

    ``distortion`` is ``(k1, k2, p1, p2, k3)`` of OpenCV's model, or ``None`` for an ideal pinhole.
    """

    width: int
    height: int
    intrinsics: Intrinsics
    distortion: tuple[float, float, float, float, float] | None = None

    def resized(self, width: int, height: int) -> Calibration:
        """The same camera at another image size (distortion coefficients are resolution-free)."""
        K = self.intrinsics.scaled(width / self.width, height / self.height)
        return Calibration(width, height, K, self.distortion)

    def undistortion_maps(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``cv2.remap`` maps from this camera's images to the ideal pinhole with the same intrinsics (None: none)."""
        if self.distortion is None:
            return None
        import cv2

        # OpenCV puts pixel centres at integer coordinates; ours sit at +0.5.
        K = self.intrinsics.matrix()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        dist = np.asarray(self.distortion, dtype=np.float64)
        return cv2.initUndistortRectifyMap(K, dist, None, K, (self.width, self.height), cv2.CV_32FC1)
