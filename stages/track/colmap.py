"""The COLMAP baseline through pycolmap: SIFT, sequential matching, incremental mapping.

Loop detection stays off (it needs a vocabulary tree, which would be downloaded). With known intrinsics
the camera is a fixed PINHOLE; with only a field-of-view guess it is a SIMPLE_RADIAL whose focal length
and distortion bundle adjustment refines.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..common import progress
from ..common.datasets import colmap_camera_to_calibration, rigid3d_to_c2w
from ..common.frames import FrameSet
from ..common.geometry import Intrinsics

log = logging.getLogger("dpsr")

# Video at CPU resolution: small images and short baselines. COLMAP's defaults (peak threshold 1/150, a 16 degree
# initial triangulation angle) find too few features and initial pairs there (measured: docs/track.md, COLMAP).
SIFT_PEAK_THRESHOLD = 0.002
MAPPER_OPTIONS = {"init_min_tri_angle": 8.0, "init_min_num_inliers": 50, "abs_pose_min_num_inliers": 15}


@dataclass
class ColmapResult:
    """What the COLMAP run produced, per frame of the frame set."""

    c2w: np.ndarray  # [N, 4, 4]; identity where not registered
    registered: np.ndarray  # [N] bool
    num_observations: np.ndarray  # [N] 2D points with a 3D point
    intrinsics: Intrinsics
    n_points3d: int
    n_models: int
    timings: dict[str, float] = field(default_factory=dict)
    log_text: str = ""


@contextlib.contextmanager
def _capture_native_stderr(path: Path) -> Iterator[None]:
    """Send file descriptor 2 (where COLMAP's C++ logging writes) to ``path`` for the duration."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def run_colmap(
    frames: FrameSet, known_intrinsics: bool, overlap: int = 10, seed: int = 0, threads: int = -1
) -> ColmapResult:
    """Run COLMAP's sparse pipeline on ``frames`` (at their working resolution, undistorted)."""
    import pycolmap

    with tempfile.TemporaryDirectory(prefix="dpsr-colmap-") as tmp:
        work = Path(tmp)
        images = work / "images"
        images.mkdir()
        file_names = [f"{k:06d}.png" for k in range(len(frames))]
        for k in progress.track(range(len(frames)), "writing frames for COLMAP"):
            cv2.imwrite(str(images / file_names[k]), frames.read(k)[..., ::-1])
        K = frames.intrinsics
        if known_intrinsics:
            reader = pycolmap.ImageReaderOptions(camera_model="PINHOLE", camera_params=f"{K.fx},{K.fy},{K.cx},{K.cy}")
        else:
            reader = pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL", camera_params=f"{K.fx},{K.cx},{K.cy},0")
        extraction = pycolmap.FeatureExtractionOptions(
            num_threads=threads, max_image_size=max(frames.width, frames.height)
        )
        extraction.sift.peak_threshold = SIFT_PEAK_THRESHOLD
        database = work / "database.db"
        log_path = work / "colmap.log"
        timings: dict[str, float] = {}
        start = time.perf_counter()
        log.info("COLMAP: extracting SIFT features from %d frames", len(frames))
        with _capture_native_stderr(log_path):
            pycolmap.extract_features(
                database,
                images,
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
        timings["extract_s"] = time.perf_counter() - start
        log.info("COLMAP: sequential matching (overlap %d, no loop detection)", overlap)
        t0 = time.perf_counter()
        pairing = pycolmap.SequentialPairingOptions(overlap=overlap, loop_detection=False)
        with _capture_native_stderr(log_path):
            pycolmap.match_sequential(
                database,
                matching_options=pycolmap.FeatureMatchingOptions(num_threads=threads),
                pairing_options=pairing,
                device=pycolmap.Device.cpu,
            )
        timings["match_s"] = time.perf_counter() - t0
        log.info("COLMAP: incremental mapping")
        t0 = time.perf_counter()
        options = pycolmap.IncrementalPipelineOptions(
            num_threads=threads,
            random_seed=seed,
            ba_refine_focal_length=not known_intrinsics,
            ba_refine_principal_point=False,
            ba_refine_extra_params=not known_intrinsics,
        )
        for key, value in MAPPER_OPTIONS.items():
            setattr(options.mapper, key, value)
        (work / "sparse").mkdir()
        with _capture_native_stderr(log_path):
            models = pycolmap.incremental_mapping(database, images, work / "sparse", options=options)
        timings["map_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - start
        log_text = log_path.read_text(errors="replace") if log_path.exists() else ""

    n = len(frames)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    registered = np.zeros(n, bool)
    observations = np.zeros(n, np.int64)
    if not models:
        return ColmapResult(c2w, registered, observations, K, 0, 0, timings, log_text)
    best = max(models.values(), key=lambda rec: rec.num_reg_images())
    index = {name: k for k, name in enumerate(file_names)}
    for image in best.images.values():
        if not image.has_pose:
            continue
        k = index[image.name]
        cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        c2w[k] = rigid3d_to_c2w(cfw)
        registered[k] = True
        observations[k] = image.num_points3D
    camera = next(iter(best.cameras.values()))
    refined = colmap_camera_to_calibration(camera).intrinsics
    return ColmapResult(c2w, registered, observations, refined, best.num_points3D(), len(models), timings, log_text)
