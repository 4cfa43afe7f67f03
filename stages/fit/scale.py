"""The depth prior's scale in the poses' units, from flow triangulated with the given poses.

A relative prior (and a pose source of any scale: COLMAP, FBA, ground truth in metres) leaves one unknown
per frame: how many scene units one unit of the prior is. Triangulating DIS flow between a frame and a
neighbour with the *given* relative pose measures depth in the poses' own units; the median ratio to the
prior's depth is the frame's scale. This seeds the per-frame alignment (later refitted to the field's
rendered depth) and sizes the fields.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..common.camera import project
from ..common.flow import DenseFlow, forward_backward_error, normalised_rays, triangulate_along_rays
from ..common.geometry import Intrinsics, invert_pose, pixel_centres

MIN_PIXELS = 100
MIN_PARALLAX_PX = 1.0


def prior_scales(
    images: dict[int, np.ndarray],
    c2w: np.ndarray,
    prior_inv: Mapping[int, np.ndarray] | Sequence[np.ndarray],
    confidence: Mapping[int, np.ndarray] | Sequence[np.ndarray],
    K: Intrinsics,
    max_offset: int = 4,
) -> dict[int, float]:
    """Per frame, ``s`` such that ``depth ~ s / prior_inv`` in the poses' units; frames that fail are left out.

    Each frame is paired with the neighbour (within ``max_offset``, among ``images``) of largest baseline whose
    flow is still mostly consistent. Pixels count when their flow is forward-backward consistent, their
    parallax beyond a pure rotation exceeds ``MIN_PARALLAX_PX`` and the triangulation reprojects within 1 px.
    """
    indices = sorted(images)
    h, w = next(iter(images.values())).shape[:2]
    flow = DenseFlow(w, h)
    prepared = {i: flow.prepare(images[i]) for i in indices}
    uv = pixel_centres(w, h).astype(np.float32)
    rays = normalised_rays(uv, K)
    scales: dict[int, float] = {}
    for pos, i in enumerate(indices):
        neighbours = [j for j in indices[max(0, pos - max_offset) : pos + max_offset + 1] if j != i]
        neighbours.sort(key=lambda j: -np.linalg.norm(c2w[j][:3, 3] - c2w[i][:3, 3]))
        for j in neighbours[:2]:
            ratio = _ratio(
                flow, prepared[i], prepared[j], uv, rays, K, invert_pose(c2w[j]) @ c2w[i], prior_inv[i], confidence[i]
            )
            if ratio is not None:
                scales[i] = ratio
                break
    return scales


def _ratio(
    flow: DenseFlow,
    a: np.ndarray,
    b: np.ndarray,
    uv: np.ndarray,
    rays: np.ndarray,
    K: Intrinsics,
    a_to_b: np.ndarray,
    prior: np.ndarray,
    conf: np.ndarray,
) -> float | None:
    fwd, bwd = flow(a, b), flow(b, a)
    err, inside = forward_backward_error(uv, fwd, bwd)
    target = uv + fwd
    R, t = a_to_b[:3, :3], a_to_b[:3, 3]
    rot_uv, _ = project(rays @ R.T.astype(np.float32), K)
    parallax = np.linalg.norm(target - rot_uv, axis=-1)
    z, reproj = triangulate_along_rays(rays, target, K, R, t)
    good = (
        inside
        & (err < 1.0)
        & (parallax > MIN_PARALLAX_PX)
        & (reproj < 1.0)
        & (z > 0)
        & np.isfinite(z)
        & (prior > 0)
        & (conf > 0.1)
    )
    if good.sum() < MIN_PIXELS:
        return None
    return float(np.median(z[good] * prior[good]))
