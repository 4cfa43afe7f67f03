"""``dpsr synth``: write a synthetic scene folder with exact ground truth.

Layout of ``OUT/`` (also in docs/artifacts.md):

``images/NNNNNN.png`` RGB frames; ``depth/NNNNNN.npy`` float32 z-depth in metres (0 = sky);
``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` in TUM RGB-D layout (c2w, OpenCV camera axes, z-up world);
``intrinsics.json``; ``transforms.json`` (nerfstudio, OpenGL axes); ``scene.json`` (config, path length,
per-frame exposure).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..common import progress
from ..common.artifacts import config_to_json
from ..common.datasets import write_intrinsics_json, write_transforms_json, write_tum_trajectory
from ..common.device import available_cores
from ..common.errors import DpsrInputError
from ..common.geometry import Calibration, Intrinsics
from .raycast import Renderer
from .scenes import SCENES, build_scene, with_object
from .trajectory import FRAME_RATES_HZ, MOTIONS, WALK_MARGIN_M, handheld, orbit, orbit_site, path_length, walk

log = logging.getLogger("dpsr")


@dataclass
class SynthConfig:
    """Options of ``dpsr synth``.

    Attributes:
        scene: ``corridor`` (>= 100 m with side rooms), ``rooms`` (a grid of rooms) or ``outdoor`` (streets).
        motion: ``walk`` (along the path, 10 Hz), ``handheld`` (held at one point and turned in bursts about all
            three axes, at most 60 degrees/s, 30 Hz) or ``orbit`` (round an object at 1-3 m, 5-15 degrees a frame).
        frames: number of frames.
        width, height: image size in pixels.
        seed: seeds the layout, textures and walk; the same seed gives the same files.
        length: metres of path to lay out (default: the scene's own, 120 m indoors, 150 m outdoors).
        distance: metres the camera walks (default: the whole path; ``walk`` only). Longer than the scene's own
            path, the path is laid out that long.
        fov: horizontal field of view in degrees.
        supersample: rays per pixel side for colour (2 means 2x2).
        exposure_drift: amplitude of a slow sinusoidal exposure change (0.05 = +-5 %); 0 turns it off.
        workers: processes rendering frames in parallel (0 = one per core).
    """

    scene: str = "corridor"
    motion: str = "walk"
    frames: int = 200
    width: int = 320
    height: int = 240
    seed: int = 0
    length: float | None = None
    distance: float | None = None
    fov: float = 70.0
    supersample: int = 2
    exposure_drift: float = 0.05
    workers: int = 0

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise DpsrInputError(f"--scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if self.motion not in MOTIONS:
            raise DpsrInputError(f"--motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if self.distance is not None and self.motion != "walk":
            raise DpsrInputError(f"--distance applies to --motion walk, not {self.motion}")
        if self.frames < 2:
            raise DpsrInputError(f"--frames must be at least 2, got {self.frames}")
        if self.width < 8 or self.height < 8:
            raise DpsrInputError(f"--size must be at least 8x8, got {self.width}x{self.height}")
        if not 10 <= self.fov <= 150:
            raise DpsrInputError(f"--fov must be within 10..150 degrees, got {self.fov}")
        if self.length is not None and self.length < 10:
            raise DpsrInputError(f"--length must be at least 10 m, got {self.length}")
        if self.distance is not None and self.distance <= 0:
            raise DpsrInputError(f"--distance must be positive, got {self.distance}")
        if self.supersample < 1:
            raise DpsrInputError("--supersample must be at least 1")


_worker_renderer: Renderer | None = None


def _init_worker(renderer: Renderer) -> None:
    global _worker_renderer
    _worker_renderer = renderer


def _render_one(args: tuple) -> tuple[int, np.ndarray, np.ndarray]:
    index, c2w, K, width, height, exposure = args
    rgb, depth = _worker_renderer.render(c2w, K, width, height, exposure)  # type: ignore[union-attr]
    return index, rgb, depth


def run(config: SynthConfig, out: Path, overwrite: bool = False) -> Path:
    """Render the scene into ``out`` (written to ``out.tmp`` first, then renamed); return ``out``."""
    config.validate()
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise DpsrInputError(f"{out} exists and is not empty (pass --overwrite to replace it)")
    rng = np.random.default_rng(config.seed)
    scene = build_scene(config.scene, rng, config.length)
    if (
        config.motion == "walk"
        and config.distance is not None
        and config.distance > path_length(scene) - 2 * WALK_MARGIN_M
    ):
        if config.length is not None:
            raise DpsrInputError(
                f"--distance {config.distance:g} m does not fit a --length {config.length:g} m layout "
                f"({path_length(scene):.0f} m of path); give a longer --length, or leave it out"
            )
        # A walk longer than the scene's own layout gets a layout long enough for it, not a shorter walk (laying
        # out L metres gives a little less once the path's corners are smoothed: lengthen until it fits).
        needed = config.distance + 2 * WALK_MARGIN_M
        length = needed
        while True:
            rng = np.random.default_rng(config.seed)
            scene = build_scene(config.scene, rng, length)
            if path_length(scene) >= needed:
                break
            length += needed - path_length(scene) + 1.0
    extra: dict = {}  # what scene.json says of the motion
    if config.motion == "walk":
        poses = walk(scene, config.frames, rng, config.distance)
    elif config.motion == "handheld":
        poses = handheld(scene, config.frames, rng)
    else:
        try:
            centre, radius = orbit_site(scene, rng)
        except ValueError as error:
            raise DpsrInputError(f"--motion orbit: {error}; try --scene rooms or outdoor") from None
        size, height = rng.uniform(0.5, 0.8), rng.uniform(0.8, 1.2)
        scene = with_object(scene, centre, size, height, radius + 0.5, rng)
        poses = orbit(centre, radius, height / 2, config.frames, rng)
        extra = {"orbit_centre_m": [float(c) for c in centre], "orbit_radius_m": radius}
    K = Intrinsics.from_fov(config.width, config.height, config.fov)
    phase = rng.uniform(0, 2 * np.pi)
    exposure = 1.0 + config.exposure_drift * np.sin(2 * np.pi * np.arange(config.frames) / 60.0 + phase)

    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    (tmp / "depth").mkdir()
    names = [f"{k:06d}" for k in range(config.frames)]
    renderer = Renderer(scene, config.supersample)
    jobs = [(k, poses[k], K, config.width, config.height, float(exposure[k])) for k in range(config.frames)]
    workers = config.workers or available_cores()
    try:
        if workers > 1:
            with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(renderer,)) as pool:
                results = pool.map(_render_one, jobs, chunksize=4)
                for k, rgb, depth in progress.track(results, f"rendering {config.scene}", total=len(jobs)):
                    _save_frame(tmp, names[k], rgb, depth)
        else:
            _init_worker(renderer)
            for job in progress.track(jobs, f"rendering {config.scene}"):
                k, rgb, depth = _render_one(job)
                _save_frame(tmp, names[k], rgb, depth)
        _write_metadata(tmp, config, scene, names, poses, K, exposure, extra)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %d frames of a %.0f m %s scene to %s", config.frames, path_length(scene), config.scene, out)
    return out


def _save_frame(folder: Path, name: str, rgb: np.ndarray, depth: np.ndarray) -> None:
    cv2.imwrite(str(folder / "images" / f"{name}.png"), rgb[..., ::-1])
    np.save(folder / "depth" / f"{name}.npy", depth)


def _write_metadata(folder, config, scene, names, poses, K, exposure, extra: dict) -> None:
    stamps = np.arange(len(names)) / FRAME_RATES_HZ[config.motion]
    write_tum_trajectory(folder / "groundtruth.txt", stamps, poses)
    header = "# timestamp filename\n"
    (folder / "rgb.txt").write_text(header + "".join(f"{t:.6f} images/{n}.png\n" for t, n in zip(stamps, names)))
    (folder / "depth.txt").write_text(header + "".join(f"{t:.6f} depth/{n}.npy\n" for t, n in zip(stamps, names)))
    calib = Calibration(config.width, config.height, K)
    write_intrinsics_json(folder / "intrinsics.json", calib)
    write_transforms_json(folder / "transforms.json", [f"images/{n}.png" for n in names], poses, calib)
    travelled = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    meta = {
        "config": json.loads(config_to_json(config)),
        "world": "metres, z up, floor at z = 0; poses are c2w in OpenCV camera axes",
        "depth": "z-depth in metres, float32 .npy, 0 where the ray hit sky",
        "path_length_m": path_length(scene),
        "walked_m": travelled,
        "exposure": [round(float(e), 6) for e in exposure],
        "frame_rate_hz": FRAME_RATES_HZ[config.motion],
        **extra,
    }
    (folder / "scene.json").write_text(json.dumps(meta, indent=1) + "\n")
