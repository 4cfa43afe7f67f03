"""``dpsr track``: camera poses for every frame, as a track artifact.

Methods: ``fba`` (feature-metric bundle adjustment from the depth prior, the default) and ``colmap`` (the
pycolmap baseline). The track artifact layout (docs/artifacts.md) is shared by every method, so evaluation and
fitting read any of them the same way.
"""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from ..common.artifacts import (
    FRAME_STATES,
    LOST,
    FrameReader,
    InputRef,
    create_artifact,
    file_sha256,
    open_artifact,
    read_frames_intrinsics,
    reserved,
)
from ..common.datasets import write_tum_trajectory
from ..common.device import seed_everything, trim_memory
from ..common.errors import DpsrInputError
from ..common.frames import GUESSED, FrameOptions, FrameSet
from ..common.geometry import invert_pose, motion
from .config import FBAConfig, GlobalBAConfig

if TYPE_CHECKING:
    from .global_ba import GlobalBAResult

log = logging.getLogger("dpsr")

STAGE = "track"
SCHEMA_VERSION = 1
METHODS = ("fba", "colmap")
FEATURES = ("learned", "image")
MIN_TURN_DEG = 1.0  # a sequence turning less, with no frame tracked with depth, is a static camera


@dataclass
class TrackConfig:
    """Options of ``dpsr track``.

    Attributes:
        method: ``fba`` or ``colmap``.
        frames: how frames are loaded (working size, intrinsics).
        features: FBA: ``learned`` (the UNet, shipped weights unless ``weights``) or ``image`` (intensity pyramid).
        weights: FBA: a feature-network weights file from ``dpsr train-fba``.
        fba: FBA solver and tracker options.
        global_ba: FBA: the global bundle adjustment over point tracks that refines the finished track
            (``corners=0``: off).
        overlap: COLMAP sequential matching: each frame is matched with this many following frames.
        seed: random seed of the mapper.
        threads: CPU threads for COLMAP (-1 = all).
    """

    method: str = "fba"
    frames: FrameOptions = field(default_factory=FrameOptions)
    features: str = "learned"
    weights: Path | None = None
    fba: FBAConfig = field(default_factory=FBAConfig)
    global_ba: GlobalBAConfig = field(default_factory=GlobalBAConfig)
    overlap: int = 10
    seed: int = 0
    threads: int = -1


def run(
    config: TrackConfig, frames_path: Path, out: Path, depth: Path | None = None, export_tum: Path | None = None
) -> Path:
    """Track the frames in ``frames_path`` and write ``out`` (a track artifact); return ``out``.

    ``depth`` (a depth artifact of the same frames) is required by ``fba``. ``export_tum`` also writes the
    trajectory as a TUM file.
    """
    if config.method not in METHODS:
        raise DpsrInputError(f"--method must be one of {', '.join(METHODS)}, got {config.method!r}")
    if config.overlap < 1:
        raise DpsrInputError(f"--overlap must be at least 1, got {config.overlap}")
    window = config.fba.window
    if window.keyframes < 0 or 0 < window.keyframes <= window.fixed:
        raise DpsrInputError(f"--window must be 0 (off) or more than {window.fixed} keyframes, got {window.keyframes}")
    if not 0.0 <= config.fba.shape_gate < 1.0:
        raise DpsrInputError(f"--shape-gate must be in [0, 1) (0: off), got {config.fba.shape_gate}")
    if config.global_ba.corners < 0 or config.global_ba.stride < 1:
        raise DpsrInputError(
            "the global bundle adjustment needs corners >= 0 (0: off) and a stride >= 1, got "
            f"{config.global_ba.corners} and {config.global_ba.stride}"
        )
    if config.features not in FEATURES:
        raise DpsrInputError(f"--features must be one of {', '.join(FEATURES)}, got {config.features!r}")
    if config.method == "fba" and depth is None:
        raise DpsrInputError("--method fba needs --depth depth.h5 (from dpsr depth on the same frames)")
    with reserved(Path(out)), reserved(Path(export_tum), "poses.txt") if export_tum is not None else nullcontext():
        return _run(config, frames_path, Path(out), depth, export_tum)


def _run(config: TrackConfig, frames_path: Path, out: Path, depth: Path | None, export_tum: Path | None) -> Path:
    frames = config.frames.load(frames_path)
    if config.method == "colmap":
        _run_colmap(config, frames, out)
    else:
        _run_fba(config, frames, Path(depth), out)
    if export_tum is not None:
        with open_artifact(out, STAGE) as (f, _):
            c2w, registered = f["poses/c2w"][()], f["poses/registered"][()]
        write_tum_trajectory(Path(export_tum), frames.timestamps[registered], c2w[registered])
    return out


def _run_colmap(config: TrackConfig, frames: FrameSet, out: Path) -> None:
    from .colmap import run_colmap

    known = frames.intrinsics_known
    if frames.intrinsics_guessed:
        log.warning(
            "no intrinsics found for %s: COLMAP starts from the %s and refines it (pass --intrinsics or --fov)",
            frames.source,
            frames.intrinsics_source,
        )
    start = time.perf_counter()
    result = run_colmap(
        frames, known_intrinsics=known, overlap=config.overlap, seed=config.seed, threads=config.threads
    )
    wall = time.perf_counter() - start
    n_reg = int(result.registered.sum())
    log.info(
        "COLMAP registered %d of %d frames (%d models, %d points) in %.1f s",
        n_reg,
        len(frames),
        result.n_models,
        result.n_points3d,
        wall,
    )
    with create_artifact(out, STAGE, config, frames=frames, schema_version=SCHEMA_VERSION) as f:
        _write_poses(f, result.c2w, result.registered)
        track = _track_group(f, config.method, wall, n_reg, len(frames))
        track.attrs["intrinsics_known"] = known
        track.attrs["n_models"] = result.n_models
        track.attrs["n_points3d"] = result.n_points3d
        for key, value in result.timings.items():
            track.attrs[key] = value
        k = track.create_dataset("intrinsics", data=result.intrinsics.as_array())
        k.attrs["order"] = "fx fy cx cy"
        k.attrs["units"] = "pixels at the working resolution; as refined by COLMAP when not known"
        obs = track.create_dataset("num_observations", data=result.num_observations)
        obs.attrs["units"] = "2D features with a triangulated 3D point, per frame"
        track.create_dataset("log", data=result.log_text)
    out.with_name(out.name + ".colmap.log").write_text(result.log_text)


def _run_fba(config: TrackConfig, frames: FrameSet, depth: Path, out: Path) -> None:
    from .features import DEFAULT_WEIGHTS, ImagePyramid, load_unet
    from .global_ba import refine_track
    from .tracker import Tracker

    # The prior is read a frame at a time as the tracker needs it, so the file stays open while it runs.
    with open_artifact(depth, "depth", frames=frames) as (f, _):
        # A frame whose depth the prior carried from another (it had no parallax of its own) holds nothing the
        # tracker's map lacks, the keyframes' own depth, and on hand-held footage anchoring on it turned the
        # rotations worse: it is tracked as a frame without depth.
        carried = f["depth/propagated_from"][()] >= 0 if "depth/propagated_from" in f else None
        inv, conf = FrameReader(f, "depth/inv_depth"), FrameReader(f, "depth/confidence", blank=carried)
        prior_model = str(f["depth"].attrs.get("model", ""))
        if inv.shape[1:] != (frames.height, frames.width):
            raise DpsrInputError(
                f"{depth.name} is {inv.shape[2]}x{inv.shape[1]}; these frames load at {frames.width}x{frames.height} "
                "(use the same --size/--max-side)"
            )
        frames = _with_prior_intrinsics(frames, f, depth)
        seed_everything(config.seed)
        inputs = [InputRef.of(depth)]
        weights_sha = ""
        if config.features == "learned":
            features = load_unet(config.weights)
            weights_file = Path(config.weights) if config.weights is not None else DEFAULT_WEIGHTS
            weights_sha = file_sha256(weights_file)
            inputs.append(InputRef(str(weights_file), weights_sha, "weights"))
        else:
            features = ImagePyramid()
        start = time.perf_counter()
        # Network priors are affine-invariant (unknown shift); the geometric prior's inverse depth is not.
        fba = replace(config.fba, fit_shift=prior_model != "geometric")
        result = Tracker(frames, inv, conf, features, fba).run()
    trim_memory()  # the tracker's freed feature maps would otherwise stay resident under the global adjustment
    fba_wall = time.perf_counter() - start
    counts = {name: int((result.state == k).sum()) for k, name in enumerate(FRAME_STATES)}
    failed = counts["lost"]
    log.info(
        "FBA (%s features) at %.1f frames/s: %s",
        config.features,
        len(frames) / fba_wall,
        ", ".join(f"{count} {name}" for name, count in counts.items()),
    )
    if len(frames) > 1 and counts["tracked"] <= 1:
        # Without translation the rotations are still measured; only a camera that did not turn either has
        # nothing to report (a static camera, a blank wall), and identity poses would be invented.
        posed = result.state != LOST
        turned = max((motion(invert_pose(result.c2w[posed][0]) @ T)[1] for T in result.c2w[posed]), default=0.0)
        if turned < MIN_TURN_DEG:
            raise DpsrInputError(
                f"the camera did not move in {frames.source}: no frame could be tracked with depth "
                f"({counts['rotation-only']} rotation-only, {failed} lost) and it turned {turned:.2f} deg at most; "
                "a static camera or a blank wall gives no trajectory"
            )
        log.warning(
            "no frame translated observably (%d rotation-only): the poses are measured rotations about one centre, "
            "their translations a motion model's (a camera turning in place has no depth to fix them)",
            counts["rotation-only"],
        )
    c2w, relative, depth_scale = result.c2w, result.relative, result.depth_scale
    refined = refine_track(frames, c2w, config.global_ba) if config.global_ba.corners > 0 else None
    if refined is not None:
        c2w = refined.c2w
        relative = np.concatenate([np.eye(4)[None], invert_pose(c2w[1:]) @ c2w[:-1]])
        # z-depths changed by depth_ratio, so the aligned inverse depths change by its inverse.
        depth_scale = depth_scale / refined.depth_ratio[:, None]
    wall = time.perf_counter() - start
    with create_artifact(out, STAGE, config, frames=frames, inputs=inputs, schema_version=SCHEMA_VERSION) as f:
        _write_poses(f, c2w, result.state != LOST)
        rel = f["poses"].create_dataset("relative", data=relative)
        rel.attrs["convention"] = "T_{k-1 -> k}: maps camera k-1 points to camera k; identity for frame 0"
        track = _track_group(f, config.method, wall, len(frames) - failed, len(frames))
        track.attrs["features"] = config.features
        track.attrs["weights_sha256"] = weights_sha
        track.attrs["frames_per_s"] = len(frames) / wall
        track.attrs["n_failed"] = failed
        for name, count in counts.items():
            track.attrs[f"n_{name.replace('-', '_')}"] = count
        ds = track.create_dataset("state", data=result.state)
        ds.attrs["meaning"] = (
            "per frame: 0 tracked (pose from its depth and features), 1 rotation-only (no depth to "
            "solve the translation: the rotation is measured, the translation a fading motion model), "
            "2 lost (no solve converged: the pose is a motion-model guess, /poses/registered false)"
        )
        track.attrs["fba_wall_s"] = fba_wall
        for name in ("converged", "cost", "iterations", "inlier_ratio", "keyframe"):
            track.create_dataset(name, data=getattr(result, name))
        _write_global_ba(track, refined, result.c2w, wall - fba_wall)
        ds = track.create_dataset("depth_scale", data=depth_scale)
        ds.attrs["meaning"] = (
            "alpha, beta of inv_depth_aligned = alpha * inv_depth_prior ** depth_exponent + beta (1 / scene unit)"
        )
        ds = track.create_dataset("depth_exponent", data=result.depth_exponent)
        ds.attrs["meaning"] = "exponent each frame's prior was raised to (1 unless --window calibrated it; unitless)"
        ds = track.create_dataset("prior_slope", data=result.prior_slope)
        ds.attrs["meaning"] = (
            "robust slope of log(aligned prior) against the log inverse depths the previous frame's points predict "
            "(1: the map's shape; unitless)"
        )
        ds = track.create_dataset("prior_carried", data=result.prior_carried)
        ds.attrs["meaning"] = (
            "slope below --shape-gate: the frame's points were carried on from the previous frame instead of its prior"
        )
        k = track.create_dataset("intrinsics", data=frames.intrinsics.as_array())
        k.attrs["order"] = "fx fy cx cy"


def _with_prior_intrinsics(frames: FrameSet, f: h5py.File, depth: Path) -> FrameSet:
    """The frames with the intrinsics their depth prior was triangulated with (its shape depends on them): taken
    over where the frames have none of their own, refused where they have others."""
    recorded, source = read_frames_intrinsics(f)
    if frames.intrinsics_guessed:
        if source.startswith(GUESSED):
            raise DpsrInputError(
                f"FBA needs intrinsics, and none were found for {frames.source}: pass --intrinsics fx,fy,cx,cy or "
                "--fov DEG"
            )
        log.info("intrinsics %s from %s, as %s was computed with them", recorded, source, depth.name)
        return frames.with_intrinsics(recorded, f"{source} (recorded in {depth.name})")
    if not np.allclose(recorded.as_array(), frames.intrinsics.as_array(), rtol=1e-6, atol=1e-6):
        raise DpsrInputError(
            f"{depth.name} was computed with intrinsics {recorded} ({source}), these frames have {frames.intrinsics} "
            f"({frames.intrinsics_source}): give track the same --intrinsics or --fov as depth"
        )
    return frames


def _write_global_ba(track, refined: GlobalBAResult | None, fba_c2w: np.ndarray, wall: float) -> None:
    track.attrs["global_ba"] = refined is not None
    if refined is None:
        return
    track.attrs["global_ba_wall_s"] = wall
    track.attrs["global_ba_points"] = refined.n_points
    track.attrs["global_ba_far_points"] = refined.n_far_points
    track.attrs["global_ba_iterations"] = refined.iterations
    track.attrs["global_ba_error_before_px"] = refined.error_before_px
    track.attrs["global_ba_error_after_px"] = refined.error_after_px
    track.attrs["global_ba_error_gate_px"] = refined.error_gate_px
    track.attrs["global_ba_resected"] = refined.resected
    track.attrs["global_ba_weak_links"] = refined.weak_links
    ds = track.create_dataset("fba_c2w", data=fba_c2w)
    ds.attrs["meaning"] = "the FBA tracker's camera-to-world poses before the global bundle adjustment (scene units)"
    ds = track.create_dataset("step_uncertainty", data=refined.step_uncertainty.astype(np.float32))
    ds.attrs["meaning"] = (
        "per frame: the standard deviation of the camera's step between the adjusted frames around it over the "
        "step's length, given the scale (the global adjustment's covariance, scaled by its residuals); above 1 the "
        "footage does not determine the translation (unitless)"
    )
    track.attrs["n_translation_undetermined"] = refined.n_translation_undetermined
    ds = track.create_dataset("global_ba_observations", data=refined.observations)
    ds.attrs["meaning"] = (
        "point-track observations per frame in the global bundle adjustment (frames with fewer than "
        "min_frame_observations followed their neighbours)"
    )


def _write_poses(f, c2w: np.ndarray, registered: np.ndarray) -> None:
    poses = f.create_group("poses")
    ds = poses.create_dataset("c2w", data=c2w)
    ds.attrs["convention"] = "camera-to-world, OpenCV camera axes (x right, y down, z forward)"
    ds.attrs["units"] = "scene units (arbitrary scale for monocular methods)"
    ds.attrs["unregistered"] = "identity (COLMAP) or a motion-model guess (FBA); see /poses/registered"
    poses.create_dataset("registered", data=registered)


def _track_group(f, method: str, wall: float, n_registered: int, n: int):
    track = f.create_group("track")
    track.attrs["method"] = method
    track.attrs["wall_s"] = wall
    track.attrs["n_registered"] = n_registered
    track.attrs["registered_share"] = n_registered / n
    return track
