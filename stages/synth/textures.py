"""Procedural surface textures, with mip pyramids so distant surfaces do not shimmer.

Every texture is periodic (``TEXELS`` texels of ``TEXEL_M`` metres), built from FFT-filtered noise or
simple patterns (bricks, tiles, panels, windows), so walls of any length can be textured seamlessly.
"""

from __future__ import annotations

import cv2
import numpy as np

TEXELS = 512
TEXEL_M = 0.0125  # so one period is 6.4 m

PLASTER, BRICK, TILES, FLAT, WOOD, CONCRETE, CEILING, CARDBOARD, FACADE, ASPHALT = range(10)
N_MATERIALS = 10
POSTER_TEXELS = 128


def fractal_noise(rng: np.random.Generator, n: int, beta: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Periodic 1/f^beta noise with zero mean and unit variance, ``[n, n]`` (or ``shape``)."""
    h, w = shape or (n, n)
    spectrum = np.fft.fft2(rng.standard_normal((h, w)))
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    radius = np.hypot(fx, fy)
    radius[0, 0] = 1.0
    spectrum /= radius**beta
    spectrum[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spectrum))
    return (out - out.mean()) / (out.std() + 1e-12)


def _grid_lines(n: int, period_texels: float, width_texels: float, offset: np.ndarray | float = 0.0) -> np.ndarray:
    """1 on lines of the given width every period (along the last axis), else 0."""
    x = (np.arange(n)[None, :] + offset) % period_texels
    return (x < width_texels).astype(np.float32)


def _colourise(gray: np.ndarray, base: tuple[float, float, float]) -> np.ndarray:
    return np.clip(gray[..., None] * np.asarray(base, dtype=np.float32), 0.0, 1.0)


def make_textures(rng: np.random.Generator) -> np.ndarray:
    """All materials as ``float32 [N_MATERIALS, TEXELS, TEXELS, 3]`` albedo in [0, 1]."""
    n = TEXELS
    tex = np.zeros((N_MATERIALS, n, n, 3), np.float32)
    rows = np.arange(n)[:, None]

    tex[PLASTER] = _colourise(
        0.78 + 0.06 * fractal_noise(rng, n, 1.6) + 0.03 * fractal_noise(rng, n, 0.8), (1.0, 0.97, 0.9)
    )

    # Bricks 24 x 7 cm with 1 cm mortar, every other course shifted by half a brick.
    course = (rows // 6) % 2
    brick_w, brick_h = 20, 6  # texels: 25 cm and 7.5 cm
    mortar = np.maximum(
        _grid_lines(n, brick_w, 1, offset=course * brick_w / 2), (rows % brick_h < 1).astype(np.float32)
    )
    brick_id = (rows // brick_h) * 1000 + (np.arange(n)[None, :] + course * brick_w // 2) // brick_w
    jitter = rng.uniform(0.75, 1.15, size=int(brick_id.max()) + 1)[brick_id]
    brick = jitter * (0.62 + 0.05 * fractal_noise(rng, n, 1.0))
    tex[BRICK] = np.where(mortar[..., None] > 0, 0.8, _colourise(brick, (0.85, 0.45, 0.32)))

    # Floor tiles 40 cm with grout, each tile its own shade.
    tile = 32
    grout = np.maximum(_grid_lines(n, tile, 1), (rows % tile < 1).astype(np.float32))
    tile_id = (rows // tile) * 100 + np.arange(n)[None, :] // tile
    shade = rng.uniform(0.8, 1.05, size=int(tile_id.max()) + 1)[tile_id]
    tile_img = shade * (0.72 + 0.04 * fractal_noise(rng, n, 1.2))
    tex[TILES] = np.where(grout[..., None] > 0, 0.35, _colourise(tile_img, (0.95, 0.93, 0.88)))

    tex[FLAT] = _colourise(0.7 + 0.004 * fractal_noise(rng, n, 2.0), (1.0, 1.0, 1.0))
    grain = fractal_noise(rng, n, 1.4, shape=(n, n))
    grain = cv2.resize(grain[:, : n // 8], (n, n), interpolation=cv2.INTER_CUBIC)  # stretched along u
    tex[WOOD] = _colourise(0.6 + 0.1 * grain + 0.04 * fractal_noise(rng, n, 0.9), (0.8, 0.58, 0.38))
    tex[CONCRETE] = _colourise(
        0.6 + 0.07 * fractal_noise(rng, n, 0.7) + 0.05 * fractal_noise(rng, n, 1.8), (0.9, 0.9, 0.88)
    )

    panel = 48  # 60 cm ceiling panels
    seams = np.maximum(_grid_lines(n, panel, 1), (rows % panel < 1).astype(np.float32))
    tex[CEILING] = np.where(
        seams[..., None] > 0, 0.55, _colourise(0.86 + 0.01 * fractal_noise(rng, n, 1.5), (1, 1, 0.98))
    )
    tex[CARDBOARD] = _colourise(0.66 + 0.08 * fractal_noise(rng, n, 1.1) + 0.05 * grain, (0.82, 0.64, 0.42))

    # Facades: 1.6 m x 3.2 m bays with a dark window in each.
    bay_u, bay_v = 128, 256
    u, v = np.arange(n)[None, :] % bay_u, rows % bay_v
    window = (u > 30) & (u < 98) & (v > 70) & (v < 190)
    facade = 0.7 + 0.06 * fractal_noise(rng, n, 1.3)
    glass = 0.18 + 0.08 * fractal_noise(rng, n, 2.2)
    tex[FACADE] = np.where(
        window[..., None], _colourise(glass, (0.7, 0.85, 1.0)), _colourise(facade, (0.9, 0.84, 0.75))
    )
    tex[ASPHALT] = _colourise(0.38 + 0.05 * fractal_noise(rng, n, 0.5) + 0.04 * fractal_noise(rng, n, 1.5), (1, 1, 1))
    return np.clip(tex, 0.0, 1.0)


def make_posters(rng: np.random.Generator, count: int = 8) -> np.ndarray:
    """High-contrast posters (shapes and text-like bars), ``float32 [count, P, P, 3]``."""
    p = POSTER_TEXELS
    out = np.zeros((count, p, p, 3), np.float32)
    for k in range(count):
        img = np.full((p, p, 3), rng.integers(40, 230, size=3), np.uint8)
        for _ in range(int(rng.integers(4, 9))):
            colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
            if rng.random() < 0.5:
                centre = tuple(int(c) for c in rng.integers(10, p - 10, size=2))
                cv2.circle(img, centre, int(rng.integers(6, 30)), colour, -1, cv2.LINE_AA)
            else:
                a, b = rng.integers(0, p, size=2), rng.integers(0, p, size=2)
                cv2.rectangle(img, tuple(int(c) for c in a), tuple(int(c) for c in b), colour, -1)
        for line in range(int(rng.integers(2, 5))):
            y = int(p * 0.62 + line * 9)
            x1 = int(rng.integers(p // 3, p - 8))
            cv2.rectangle(img, (8, y), (x1, y + 4), (20, 20, 20), -1)
        out[k] = img.astype(np.float32) / 255.0
    return out


class MipPyramid:
    """Box-filtered levels of a stack of square periodic textures, flattened for one gather per lookup.

    Level ``l`` has ``size / 2**l`` texels a side; all levels live in one ``[texels, 3]`` table.
    """

    def __init__(self, textures: np.ndarray, min_size: int = 4):
        levels = [textures.astype(np.float32)]
        while levels[-1].shape[1] > min_size:
            t = levels[-1]
            levels.append(0.25 * (t[:, 0::2, 0::2] + t[:, 1::2, 0::2] + t[:, 0::2, 1::2] + t[:, 1::2, 1::2]))
        self.n_levels = len(levels)
        self.sizes = np.array([lv.shape[1] for lv in levels], dtype=np.int64)
        self.offsets = np.cumsum([0] + [lv[..., 0].size for lv in levels[:-1]]).astype(np.int64)
        self.table = np.concatenate([lv.reshape(-1, 3) for lv in levels])

    def sample(
        self, material: np.ndarray, u: np.ndarray, v: np.ndarray, footprint: np.ndarray, texel_m: float | np.ndarray
    ) -> np.ndarray:
        """Albedo at surface coordinates ``(u, v)`` (metres, or texels when ``texel_m`` is 1),
        from the level whose texels best match ``footprint`` (same units)."""
        ratio = np.maximum(footprint / texel_m, 1.0)
        level = np.minimum(np.log2(ratio).astype(np.int64), self.n_levels - 1)
        size = self.sizes[level]
        scale = texel_m * (self.sizes[0] // size)
        iu = np.floor(u / scale).astype(np.int64) % size
        iv = np.floor(v / scale).astype(np.int64) % size
        return self.table[self.offsets[level] + (material * size + iv) * size + iu]
