"""Analytic ray casting of a :class:`~stages.synth.scenes.Scene`, with shading and supersampling.

All rays of a frame share one origin, so walls are culled by horizontal angle: rays are sorted by their
azimuth and cut into bins of equal size, and each bin is intersected only with the wall segments whose
angular extent (seen from the camera) overlaps the bin. The result is exact; the culling only skips
pairs that cannot intersect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common.camera import backproject
from ..common.geometry import Intrinsics, pixel_centres
from . import textures as tx
from .scenes import Scene

FLOOR, CEILING, WALL, TOP, SKY = range(5)
LIGHT = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
AMBIENT, DIFFUSE = 0.5, 0.5
_EPS = 1e-6


@dataclass
class Hits:
    """First surface along each ray: parameter ``t`` (for the unnormalised direction), what was hit."""

    t: np.ndarray
    kind: np.ndarray
    index: np.ndarray  # wall segment or box index
    along: np.ndarray  # position along the wall segment, metres from its start


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray, n_bins: int = 96) -> Hits:
    """Intersect rays ``origin + t * dirs`` (``dirs`` ``[N, 3]``) with the scene."""
    n = len(dirs)
    t_best = np.full(n, np.inf)
    kind = np.full(n, SKY)
    index = np.full(n, -1)
    along = np.zeros(n)
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(dz < -_EPS, -origin[2] / dz, np.inf)
        t_ceil = (
            np.where(dz > _EPS, (scene.ceiling - origin[2]) / dz, np.inf)
            if scene.ceiling is not None
            else np.full(n, np.inf)
        )
    better = t_floor < t_best
    t_best[better], kind[better] = t_floor[better], FLOOR
    better = t_ceil < t_best
    t_best[better], kind[better] = t_ceil[better], CEILING

    walls = scene.walls
    yaw = np.arctan2(dirs[:, 1].mean(), dirs[:, 0].mean())
    ray_angle = _wrap(np.arctan2(dirs[:, 1], dirs[:, 0]) - yaw)
    a0 = _wrap(np.arctan2(walls.p0[:, 1] - origin[1], walls.p0[:, 0] - origin[0]) - yaw)
    a1 = _wrap(np.arctan2(walls.p1[:, 1] - origin[1], walls.p1[:, 0] - origin[0]) - yaw)
    lo, hi = np.minimum(a0, a1), np.maximum(a0, a1)
    wraps = hi - lo > np.pi  # the segment's extent passes behind the camera, through +-pi
    order = np.argsort(ray_angle)
    edge = walls.p1 - walls.p0
    seg_len = np.linalg.norm(edge, axis=1)
    to_p0 = walls.p0 - origin[:2]
    for chunk in np.array_split(order, min(n_bins, max(1, n // 64))):
        if len(chunk) == 0:
            continue
        b0, b1 = ray_angle[chunk[0]], ray_angle[chunk[-1]]
        segs = np.flatnonzero(np.where(wraps, (b1 >= hi) | (b0 <= lo), (hi >= b0) & (lo <= b1)))
        if len(segs) == 0:
            continue
        d = dirs[chunk]
        ex, ey = edge[segs, 0], edge[segs, 1]
        wx, wy = to_p0[segs, 0], to_p0[segs, 1]
        dx, dy = d[:, 0:1], d[:, 1:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = dx * ey - dy * ex
            t = (wx * ey - wy * ex) / denom
            s = (wx * dy - wy * dx) / denom
            z = origin[2] + t * d[:, 2:3]
            ok = (t > _EPS) & (s >= 0) & (s <= 1) & (z >= walls.z0[segs]) & (z <= walls.z1[segs])
        t = np.where(ok, t, np.inf)
        k = np.argmin(t, axis=1)
        t_wall = t[np.arange(len(chunk)), k]
        better = t_wall < t_best[chunk]
        rows = chunk[better]
        t_best[rows], kind[rows], index[rows] = t_wall[better], WALL, segs[k[better]]
        along[rows] = s[better, k[better]] * seg_len[segs[k[better]]]
        boxes = np.unique(walls.box[segs])
        boxes = boxes[boxes >= 0]
        if len(boxes):
            _hit_tops(scene, origin, d, chunk, boxes, t_best, kind, index)
    return Hits(t_best, kind, index, along)


def _hit_tops(scene, origin, d, chunk, boxes, t_best, kind, index) -> None:
    """Box tops, for the boxes whose faces fall in this bin (a top lies within its faces' extent)."""
    lo, hi = scene.box_lo[boxes], scene.box_hi[boxes]
    below = origin[2] > hi[:, 2]
    if not below.any():
        return
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (hi[:, 2] - origin[2]) / d[:, 2:3]
        x = origin[0] + t * d[:, 0:1]
        y = origin[1] + t * d[:, 1:2]
        ok = below & (t > _EPS) & (x >= lo[:, 0]) & (x <= hi[:, 0]) & (y >= lo[:, 1]) & (y <= hi[:, 1])
    t = np.where(ok, t, np.inf)
    k = np.argmin(t, axis=1)
    t_top = t[np.arange(len(chunk)), k]
    better = t_top < t_best[chunk]
    rows = chunk[better]
    t_best[rows], kind[rows], index[rows] = t_top[better], TOP, boxes[k[better]]


def shade(
    scene: Scene,
    mips: tx.MipPyramid,
    poster_mips: tx.MipPyramid,
    origin: np.ndarray,
    dirs: np.ndarray,
    hits: Hits,
    focal_px: float,
) -> np.ndarray:
    """Colour ``float32 [N, 3]`` of each ray's hit: albedo x tint x (ambient + diffuse), sky where nothing."""
    n = len(dirs)
    colour = np.empty((n, 3), np.float32)
    ray_len = np.linalg.norm(dirs, axis=1)
    walls = scene.walls
    kind = hits.kind
    surface = kind != SKY
    t = np.where(surface, hits.t, 0.0)
    points = origin + t[:, None] * dirs
    # Per ray: material, tint, texture coordinates, |cos| of incidence and the Lambert term.
    material = np.full(n, tx.CEILING, np.int64)
    tint = np.ones((n, 3), np.float32)
    u, v = points[:, 0].copy(), points[:, 1].copy()
    cos_incidence = np.abs(dirs[:, 2]) / ray_len
    lambert = np.full(n, max(LIGHT[2], 0.0))

    wall = np.flatnonzero(kind == WALL)
    seg = hits.index[wall]
    normal = walls.normal[seg]
    material[wall] = walls.material[seg]
    tint[wall] = walls.tint[seg]
    u[wall] = hits.along[wall] + walls.u0[seg]
    v[wall] = points[wall, 2]
    cos_incidence[wall] = np.abs((normal * dirs[wall, :2]).sum(1)) / ray_len[wall]
    lambert[wall] = np.clip(normal[:, 0] * LIGHT[0] + normal[:, 1] * LIGHT[1], 0.0, None)

    floor = np.flatnonzero(kind == FLOOR)
    ny, nx = scene.floor_material.shape
    j = np.clip(((points[floor, 0] - scene.origin[0]) / scene.floor_cell).astype(np.int64), 0, nx - 1)
    i = np.clip(((points[floor, 1] - scene.origin[1]) / scene.floor_cell).astype(np.int64), 0, ny - 1)
    material[floor] = scene.floor_material[i, j]
    tint[floor] = scene.floor_tint[i, j]
    material[kind == TOP] = tx.CARDBOARD
    lambert[kind == CEILING] = 0.0  # the light comes from above

    footprint = t * ray_len / focal_px / np.maximum(cos_incidence, 0.25)
    albedo = mips.sample(material, u, v, footprint, tx.TEXEL_M)

    # Posters are decals on their wall piece.
    has_poster = walls.poster[seg] >= 0
    if has_poster.any():
        rows, pseg = wall[has_poster], seg[has_poster]
        rect = walls.poster_rect[pseg]
        a, z = hits.along[rows], points[rows, 2]
        inside = (a >= rect[:, 0]) & (a <= rect[:, 1]) & (z >= rect[:, 2]) & (z <= rect[:, 3])
        rows, pseg, rect, a, z = rows[inside], pseg[inside], rect[inside], a[inside], z[inside]
        texel_m = (rect[:, 1] - rect[:, 0]) / tx.POSTER_TEXELS
        pu = (a - rect[:, 0]) / texel_m
        pv = (rect[:, 3] - z) / (rect[:, 3] - rect[:, 2]) * tx.POSTER_TEXELS
        foot = footprint[rows] / texel_m
        albedo[rows] = poster_mips.sample(walls.poster[pseg], pu, pv, foot, 1.0)
        tint[rows] = 1.0

    colour[:] = albedo * tint * (AMBIENT + DIFFUSE * lambert)[:, None].astype(np.float32)
    sky = ~surface
    if sky.any():
        elevation = np.clip(dirs[sky, 2] / ray_len[sky], 0, 1)[:, None]
        colour[sky] = (1 - elevation) * np.array([0.78, 0.85, 0.95]) + elevation * np.array([0.35, 0.55, 0.9])
    return colour


def camera_rays(c2w: np.ndarray, K: Intrinsics, width: int, height: int) -> np.ndarray:
    """World directions with unit camera-z through every pixel centre, ``[H * W, 3]`` row-major."""
    d = backproject(pixel_centres(width, height).reshape(-1, 2), np.ones(width * height), K)
    x, y = d[:, :1], d[:, 1:2]
    R = c2w[:3, :3]
    # Written out rather than as a matmul: BLAS threads would fight the rendering worker processes.
    return x * R[:, 0] + y * R[:, 1] + R[:, 2]


class Renderer:
    """Renders RGB (supersampled) and exact z-depth of a scene from c2w poses."""

    def __init__(self, scene: Scene, supersample: int = 2):
        self.scene = scene
        self.supersample = supersample
        self.mips = tx.MipPyramid(scene.textures)
        self.poster_mips = tx.MipPyramid(scene.posters)

    def render(
        self, c2w: np.ndarray, K: Intrinsics, width: int, height: int, exposure: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return ``uint8 [H, W, 3]`` RGB and ``float32 [H, W]`` z-depth in metres (0 where nothing was hit)."""
        ss = self.supersample
        origin = c2w[:3, 3]
        dirs = camera_rays(c2w, K.scaled(ss), width * ss, height * ss)
        hits = cast(self.scene, origin, dirs)
        rgb = shade(self.scene, self.mips, self.poster_mips, origin, dirs, hits, K.fx * ss)
        rgb = rgb.reshape(height, ss, width, ss, 3).mean((1, 3)) * exposure
        centre = camera_rays(c2w, K, width, height)
        depth_hits = cast(self.scene, origin, centre)
        # Directions have unit camera-z, so the ray parameter is the z-depth.
        depth = np.where(depth_hits.kind == SKY, 0.0, depth_hits.t).reshape(height, width).astype(np.float32)
        return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), depth
