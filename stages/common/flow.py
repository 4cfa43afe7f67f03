"""Dense optical flow (OpenCV DIS) and two-view triangulation along rays, for every stage that needs them.

DIS on small frames is unreliable, so frames are enlarged to at least ``min_side`` pixels before the flow
is computed, and the flow is brought back to the working resolution. Intensities are normalised to the
same mean and contrast, so exposure changes do not read as motion.
"""

from __future__ import annotations

import cv2
import numpy as np

from .camera import backproject, in_front, project
from .geometry import Intrinsics, pixel_centres, vector_norm

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class DenseFlow:
    """DIS optical flow between frames of one working resolution.

    Args:
        width, height: working resolution of the frames and of the returned flow.
        preset: DIS preset name (``ultrafast``, ``fast``, ``medium``).
        min_side: the frames are enlarged by an integer factor until their longer side reaches this.
    """

    def __init__(self, width: int, height: int, preset: str = "medium", min_side: int = 320) -> None:
        self.width, self.height = width, height
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
        self.upsample = max(1, -(-min_side // max(width, height)))

    def prepare(self, rgb: np.ndarray) -> np.ndarray:
        """An ``[H, W, 3]`` uint8 RGB frame as the normalised, enlarged grey image the flow works on."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        gray = (gray - gray.mean()) / max(float(gray.std()), 1.0) * 48.0 + 128.0
        if self.upsample > 1:
            gray = cv2.resize(gray, None, fx=self.upsample, fy=self.upsample, interpolation=cv2.INTER_CUBIC)
        return np.clip(gray, 0, 255).astype(np.uint8)

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Flow ``[H, W, 2]`` (pixels of the working resolution) from prepared image ``a`` to ``b``."""
        flow = self._dis.calc(a, b, None)
        if self.upsample > 1:
            flow = cv2.resize(flow, (self.width, self.height), interpolation=cv2.INTER_AREA) / self.upsample
        return flow

    def warped(self, a: np.ndarray, b: np.ndarray, H: np.ndarray) -> np.ndarray:
        """Flow from ``a`` to ``b`` found against ``b`` pre-warped by the homography ``H`` (a -> b, working-resolution
        pixel coordinates with centres at +0.5): DIS then only has to find what ``H`` does not explain, which keeps
        a fast turn within its reach. Returned as the plain flow ``H(p + f) - p`` to ``b`` itself."""
        s = float(self.upsample)
        enlarge = np.diag([s, s, 1.0])
        centre = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])  # OpenCV indices to +0.5 coordinates
        to_b = np.linalg.inv(centre) @ enlarge @ H @ np.linalg.inv(enlarge) @ centre
        b_warped = cv2.warpPerspective(
            b,
            to_b,
            (b.shape[1], b.shape[0]),
            flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        flow = self(a, b_warped)
        uv = pixel_centres(self.width, self.height)
        x = (uv + flow).reshape(-1, 2)
        mapped = np.c_[x, np.ones(len(x))] @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            target = mapped[:, :2] / mapped[:, 2:]
        return (target.reshape(uv.shape) - uv).astype(np.float32)


def forward_backward_error(uv: np.ndarray, forward: np.ndarray, backward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of the first frame: ``|F(p) + B(p + F(p))|`` and whether ``p + F(p)`` lands inside the image.

    ``uv [H, W, 2]`` are the pixel centres (+0.5 convention); a target outside the image has an infinite error.
    """
    h, w = forward.shape[:2]
    target = uv + forward
    back = cv2.remap(
        backward,
        target[..., 0] - 0.5,
        target[..., 1] - 0.5,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(1e6, 1e6),
    )
    inside = (target[..., 0] > 0) & (target[..., 0] < w) & (target[..., 1] > 0) & (target[..., 1] < h)
    return vector_norm(forward + back), inside


def normalised_rays(uv: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Rays ``[..., 3]`` with ``z = 1`` through pixels ``uv [..., 2]``."""
    return backproject(uv, np.ones(uv.shape[:-1], np.float32), K).astype(np.float32)


def triangulate_along_rays(
    rays_a: np.ndarray, target_uv: np.ndarray, K: Intrinsics, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depth in camera a of each ray ``rays_a [..., 3]`` (z = 1) seen at ``target_uv`` in camera b.

    Closed form: the depth ``z`` that brings ``R (z d_a) + t`` closest to the ray through the target (a
    least-squares fit of the cross product with that ray). ``(R, t)`` maps camera a points to camera b.

    Returns:
        ``z`` (may be negative or not finite where the geometry is degenerate) and the reprojection error in
        pixels of the triangulated point in camera b.
    """
    rot = rays_a @ R.T.astype(np.float32)
    d_b = normalised_rays(target_uv, K)
    a = np.cross(rot, d_b)
    b = np.cross(np.broadcast_to(t.astype(np.float32), d_b.shape), d_b)
    z = -(a * b).sum(-1) / np.maximum((a * a).sum(-1), 1e-12)
    point_b = rot * z[..., None] + t.astype(np.float32)
    proj, z_b = project(point_b, K)
    error = np.where(in_front(z_b), vector_norm(proj - target_uv), np.inf)
    return z, error
