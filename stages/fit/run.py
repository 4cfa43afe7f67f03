"""``dpsr fit``: radiance fields of the scene, as a fit artifact.

Two modes:

* ``--track track.h5``: incremental joint learning (:mod:`.incremental`): a chain of local fields, poses
  refined with them, starting from the tracker's relative motion. Resumable with ``--resume``.
* ``--poses`` (a track artifact, or ground truth): the poses are held fixed and one field is trained on all
  training frames: the paper's "w COLMAP" setting.

Every ``holdout``-th frame (frame 0 included) is held out of the training, as LocalRF does, and the split is
recorded.
"""

from __future__ import annotations

import logging
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from ..common import progress
from ..common.artifacts import (
    LOST,
    TRACKED,
    FrameReader,
    InputRef,
    create_artifact,
    open_artifact,
    read_array,
    reserved,
    resumable_artifact,
)
from ..common.datasets import load_ground_truth
from ..common.device import resolve_device, seed_everything, trim_memory
from ..common.errors import DpsrInputError
from ..common.frames import FrameOptions, FrameSet
from ..common.geometry import Intrinsics, invert_pose
from ..common.radiance import vm_kernel
from ..common.radiance.appearance import IDENTITY, apply_affine
from ..common.radiance.field import FieldConfig, VMField
from ..common.radiance.volume import SamplingConfig, render_image
from .incremental import ClosedField, IncrementalConfig, IncrementalFit, LoopInputs
from .losses import psnr_from_mse
from .scale import prior_scales
from .trainer import DepthAlignment, FieldTrainer, FieldTrainingConfig, FrameStore, PoseSet

log = logging.getLogger("dpsr")

STAGE = "fit"
SCHEMA_VERSION = 1


@dataclass
class FitConfig:
    """Options of ``dpsr fit``.

    Attributes:
        frames: how frames are loaded.
        train: optimisation schedule of a field.
        sampling: ray sampling (``sampling.surface = 0`` turns depth-guided sampling off).
        field: ranks and shader of a field.
        incremental: schedule and losses of the incremental mode (``--track``).
        holdout: every ``holdout``-th frame is a test view (0 = none).
        radius: world units per field unit; 0 = from the camera path and the scene depth.
        device: ``auto``, ``cpu`` or ``cuda``.
        kernel: the factor lookup on the CPU: ``auto``, ``fused`` (the compiled kernel) or ``torch`` (reference).
        seed: random seed (initialisation and ray selection).
        preset: the named schedule (:mod:`.presets`) the options started from.
    """

    frames: FrameOptions = field(default_factory=FrameOptions)
    train: FieldTrainingConfig = field(default_factory=FieldTrainingConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    incremental: IncrementalConfig = field(default_factory=IncrementalConfig)
    field: FieldConfig = field(default_factory=FieldConfig)  # last: the name shadows dataclasses.field below it
    holdout: int = 10
    radius: float = 0.0
    device: str = "auto"
    kernel: str = "auto"
    seed: int = 0
    preset: str = "default"


class PriorFrames:
    """A depth artifact's ``[N, H, W]`` dataset read a frame at a time, resized to the fit's ``width x height``:
    a long sequence's prior is never held whole (the incremental fit holds a window of it)."""

    def __init__(self, reader: FrameReader, width: int, height: int) -> None:
        self._reader, self._size = reader, (width, height)

    def __len__(self) -> int:
        return len(self._reader)

    def __getitem__(self, k: int) -> np.ndarray:
        """Frame ``k`` as float32 ``[H, W]``."""
        if not 0 <= k < len(self):
            raise IndexError(k)
        frame = self._reader[k]
        if frame.shape[::-1] != self._size:
            frame = cv2.resize(frame, self._size, interpolation=cv2.INTER_AREA)
        return frame


@dataclass
class Inputs:
    """What a fit reads, resolved and checked."""

    frames: FrameSet
    c2w: np.ndarray
    intrinsics: Intrinsics
    pose_source: str
    prior: PriorFrames | None  # inverse depth at the fit's resolution, by frame
    confidence: PriorFrames | None
    prior_model: str
    refs: list[InputRef]


def test_split(n: int, holdout: int) -> np.ndarray:
    """``[n]`` bool, True for held-out frames: every ``holdout``-th, frame 0 included (LocalRF)."""
    test = np.zeros(n, bool)
    if holdout > 0:
        test[::holdout] = True
    return test


def run(
    config: FitConfig,
    frames_path: Path,
    out: Path,
    poses: Path | str | None = None,
    depth: Path | None = None,
    track: Path | None = None,
    resume: bool = False,
) -> Path:
    """Fit the frames in ``frames_path``; write ``out``; return it.

    With ``track``: incremental joint learning from the track's relative motion (``resume`` continues an
    interrupted run from its last closed field). With ``poses``: one field on poses held fixed.
    """
    if (poses is None) == (track is None):
        raise DpsrInputError(
            "give either --track track.h5 (incremental, poses refined) or --poses (fixed poses), not both or neither"
        )
    with reserved(Path(out)):
        return _run(config, frames_path, Path(out), poses, depth, track, resume)


def _run(
    config: FitConfig,
    frames_path: Path,
    out: Path,
    poses: Path | str | None,
    depth: Path | None,
    track: Path | None,
    resume: bool,
) -> Path:
    with ExitStack() as open_inputs:
        if track is not None:
            return _run_incremental(config, Path(frames_path), Path(out), Path(track), depth, resume, open_inputs)
        return _run_fixed(config, Path(frames_path), out, poses, depth, open_inputs)


def _run_fixed(
    config: FitConfig, frames_path: Path, out: Path, poses: Path | str, depth: Path | None, open_inputs: ExitStack
) -> Path:
    device, frames, inputs, test, rng = _prepare(config, frames_path, poses, depth, open_inputs)
    start = time.perf_counter()

    store = FrameStore(frames.width, frames.height, device)
    for i in range(len(frames)):
        store.add(
            i,
            frames.read(i),
            None if inputs.prior is None else inputs.prior[i],
            None if inputs.confidence is None else inputs.confidence[i],
        )
    alignment = _alignment(inputs)
    centre, radius, scene_depth = _field_frame(config, inputs, store, alignment)
    log.info(
        "field centre %s, radius %.3g (scene depth %.3g, in the poses' units)",
        np.round(centre, 3).tolist(),
        radius,
        scene_depth,
    )

    generator = torch.Generator().manual_seed(config.seed)
    vm = VMField(config.field, min(config.train.start_res, config.train.final_res), centre, radius, generator).to(
        device
    )
    pose_set = PoseSet(inputs.c2w).to(device).freeze()
    train_spec = config.train
    trainer = FieldTrainer(
        vm, pose_set, inputs.intrinsics.as_array(), store, alignment, train_spec, config.sampling, rng
    )
    train_ids = [int(i) for i in np.nonzero(~test)[0]]
    for step in progress.track(range(train_spec.iters), "fit"):
        trainer.step(train_ids)
        if step % 100 == 99:
            trim_memory()
    train_s = time.perf_counter() - start
    rays_per_s = train_spec.iters * train_spec.rays / train_s

    test_ids = [int(i) for i in np.nonzero(test)[0]]
    psnrs = _test_psnr(vm, pose_set, inputs.intrinsics, store, test_ids, config.sampling)
    wall = time.perf_counter() - start
    mean_psnr = float(np.mean(psnrs)) if psnrs else float("nan")
    log.info(
        "fit %d iterations in %.0f s (%.0f rays/s); held-out PSNR %.2f dB on %d frames",
        train_spec.iters,
        train_s,
        rays_per_s,
        mean_psnr,
        len(test_ids),
    )

    with create_artifact(out, STAGE, config, frames=frames, inputs=inputs.refs, schema_version=SCHEMA_VERSION) as f:
        poses_g = f.create_group("poses")
        ds = poses_g.create_dataset("c2w", data=pose_set.matrices())
        ds.attrs["convention"] = "camera-to-world, OpenCV camera axes (x right, y down, z forward)"
        ds.attrs["units"] = f"the units of the pose source ({inputs.pose_source})"
        poses_g.create_dataset("registered", data=np.ones(len(frames), bool))
        g = f.create_group("fit")
        g.attrs.update(
            {
                "mode": "fixed-poses",
                "pose_source": inputs.pose_source,
                "prior_model": inputs.prior_model,
                "wall_s": wall,
                "train_s": train_s,
                "rays_per_s": rays_per_s,
                "n_fields": 1,
                "test_psnr_mean": mean_psnr,
                "device": device,
            }
        )
        k = g.create_dataset("intrinsics", data=inputs.intrinsics.as_array())
        k.attrs["order"] = "fx fy cx cy"
        g.create_dataset("test", data=test).attrs["meaning"] = (
            f"held out of training: every {config.holdout}-th frame, frame 0 included"
        )
        ab = g.create_dataset("depth_alignment", data=np.nan_to_num(alignment.scale_shift, nan=0.0))
        ab.attrs["meaning"] = "a, b: inverse depth in world units = a * prior + b; 0, 0 where never fitted"
        g.create_dataset("test_psnr", data=np.asarray(psnrs, np.float64)).attrs["frames"] = np.asarray(
            test_ids, np.int64
        )
        fg = f.create_group("fields/000")
        vm.write(fg)
        fg.attrs["frames"] = np.asarray(train_ids, np.int64)
        fg.attrs["frame_range"] = np.asarray([0, len(frames)], np.int64)
        for name in ("step", "total", "photometric", "depth", "psnr"):
            fg.create_dataset(f"log/{name}", data=np.asarray(getattr(trainer.log, name), np.float64))
    return Path(out)


def _check(config: FitConfig) -> None:
    t, s = config.train, config.sampling
    for name, value in (("--iters", t.iters), ("--rays", t.rays), ("--samples", s.strat), ("--final-res", t.final_res)):
        if value < 1:
            raise DpsrInputError(f"{name} must be at least 1, got {value}")
    if s.surface < 0:
        raise DpsrInputError(f"--surface-samples must be 0 or more, got {s.surface}")


def _read_inputs(
    frames: FrameSet,
    frames_path: Path,
    poses: Path | str,
    depth: Path | None,
    open_inputs: ExitStack,
    refine: bool = False,
) -> Inputs:
    """The poses (and intrinsics) the fit starts from, and the depth prior (its artifact left open on
    ``open_inputs``, read as frames are needed). With ``refine`` (the incremental fit, which refines poses),
    frames an FBA track lost start from the track's motion-model guess; fixed poses must all be measured."""
    refs: list[InputRef] = []
    K = frames.intrinsics
    if str(poses) == "gt":
        poses = (
            frames_path
            if (frames_path / "groundtruth.txt").exists() or (frames_path / "transforms.json").exists()
            else frames_path.parent
        )
    poses = Path(poses)
    if poses.suffix == ".h5":
        with open_artifact(poses, "track", frames=frames) as (f, _):
            c2w = read_array(f, "poses/c2w")
            registered = read_array(f, "poses/registered").astype(bool)
            if "track/intrinsics" in f:
                # The track's intrinsics are at its working size; the fit may work at another.
                sx = frames.width / int(f["frames/intrinsics"].attrs["width"])
                sy = frames.height / int(f["frames/intrinsics"].attrs["height"])
                K = Intrinsics(*read_array(f, "track/intrinsics").tolist()).scaled(sx, sy)
            source = f"track:{f['track'].attrs.get('method', '?')}"
            if refine and "track/state" in f:
                registered |= read_array(f, "track/state") == LOST
        refs.append(InputRef.of(poses))
        if not registered.all():
            missing = [frames.names[i] for i in np.nonzero(~registered)[0][:3]]
            raise DpsrInputError(
                f"{poses.name} has no pose for {int((~registered).sum())} of {len(frames)} frames (e.g. "
                f"{', '.join(missing)}); fit needs every frame posed"
            )
    else:
        truth = load_ground_truth(poses)
        idx = truth.match(frames.names)
        if (idx < 0).any():
            missing = [frames.names[i] for i in np.nonzero(idx < 0)[0][:3]]
            raise DpsrInputError(
                f"ground truth {poses} has no pose for {int((idx < 0).sum())} of {len(frames)} frames (e.g. "
                f"{', '.join(missing)})"
            )
        c2w = truth.c2w[idx]
        source = "ground-truth"
        refs.append(InputRef(str(poses), "", "ground-truth"))
    prior = confidence = None
    model = ""
    if depth is not None:
        f, _ = open_inputs.enter_context(open_artifact(depth, "depth", frames=frames))
        prior = PriorFrames(FrameReader(f, "depth/inv_depth"), frames.width, frames.height)
        confidence = PriorFrames(FrameReader(f, "depth/confidence"), frames.width, frames.height)
        model = str(f["depth"].attrs.get("model", ""))
        refs.append(InputRef.of(depth))
    return Inputs(frames, c2w, K, source, prior, confidence, model, refs)


def _field_frame(
    config: FitConfig, inputs: Inputs, store: FrameStore, alignment: DepthAlignment
) -> tuple[np.ndarray, float, float]:
    """Centre and radius of the field, and the scene's median depth; seeds the prior alignment."""
    positions = inputs.c2w[:, :3, 3]
    centre = positions.mean(0)
    half_extent = float(np.abs(positions - centre).max())
    scene_depth = 0.0
    if inputs.prior is not None:
        n = len(inputs.frames)
        images = {i: inputs.frames.read(i) for i in range(n)}
        scales = prior_scales(images, inputs.c2w, inputs.prior, inputs.confidence, inputs.intrinsics)
        if scales:
            fallback = float(np.median(list(scales.values())))
            for i in range(n):
                alignment.set(i, 1.0 / scales.get(i, fallback))
            scene_depth = float(
                np.median([scales.get(i, fallback) / max(float(np.median(inputs.prior[i])), 1e-9) for i in range(n)])
            )
        else:
            log.warning(
                "could not measure the depth prior's scale from the poses (too little parallax); the field will "
                "guide its own samples at first"
            )
    radius = config.radius or max(1.1 * half_extent, scene_depth) or 1.0
    return centre, radius, scene_depth


def _test_psnr(
    vm: VMField, poses: PoseSet, K: Intrinsics, store: FrameStore, ids: list[int], sampling: SamplingConfig
) -> list[float]:
    """PSNR of each held-out frame, rendered at the store's resolution."""
    psnrs = []
    intr = torch.as_tensor(K.as_array(), dtype=torch.float32, device=store.device)
    for i in ids:
        c2w = poses(torch.tensor([i], device=store.device))[0]
        rgb = render_image(vm, intr, c2w, store.width, store.height, sampling)["rgb"].clamp(0, 1)
        target = store.rgb[i].float().reshape(store.height, store.width, 3) / 255.0
        mse = float((rgb - target).square().mean())
        psnrs.append(psnr_from_mse(mse))
    return psnrs


def _read_track(
    frames: FrameSet, track: Path, c2w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
    """Relative motions ``T_{k-1 -> k}`` (from the poses where the track has none), the frames' states (every
    frame tracked in a track without them, COLMAP's), FBA's depth scale, the method."""
    with open_artifact(track, "track", frames=frames) as (f, _):
        relative = read_array(f, "poses/relative") if "poses/relative" in f else None
        state = (
            read_array(f, "track/state").astype(np.uint8)
            if "track/state" in f
            else np.full(len(frames), TRACKED, np.uint8)
        )
        scale = read_array(f, "track/depth_scale") if "track/depth_scale" in f else None
        method = str(f["track"].attrs.get("method", "?"))
    if relative is None:
        relative = np.stack([np.eye(4)] + [invert_pose(c2w[k]) @ c2w[k - 1] for k in range(1, len(c2w))])
    return relative, state, scale, method


def _prepare(
    config: FitConfig,
    frames_path: Path,
    poses: Path | str,
    depth: Path | None,
    open_inputs: ExitStack,
    refine: bool = False,
) -> tuple[str, FrameSet, Inputs, np.ndarray, np.random.Generator]:
    """What both fits start with: the checked config, the device, frames and inputs, the held-out split, a seeded
    generator (``poses`` is the fixed poses, or the track whose poses start the incremental fit, ``refine``)."""
    _check(config)
    device = resolve_device(config.device)
    vm_kernel.use(config.kernel)
    frames = config.frames.load(frames_path)
    inputs = _read_inputs(frames, frames_path, poses, depth, open_inputs, refine)
    test = test_split(len(frames), config.holdout)
    if test.all():
        raise DpsrInputError(f"--holdout {config.holdout} leaves no training frame among {len(frames)}")
    return device, frames, inputs, test, seed_everything(config.seed)


def _alignment(inputs: Inputs) -> DepthAlignment:
    # Network priors are affine-invariant (unknown shift); the geometric prior's inverse depth is not. The
    # alignment and L_d (through the trainer) grant a frame's prior a shift only where it has one.
    return DepthAlignment(len(inputs.frames), shift=inputs.prior_model != "geometric")


def _run_incremental(
    config: FitConfig,
    frames_path: Path,
    out: Path,
    track: Path,
    depth: Path | None,
    resume: bool,
    open_inputs: ExitStack,
) -> Path:
    device, frames, inputs, test, _ = _prepare(
        config, frames_path, track, depth, open_inputs, config.incremental.refine_poses
    )
    relative, state, depth_scale, method = _read_track(frames, track, inputs.c2w)
    track_c2w, K = inputs.c2w, inputs.intrinsics
    n = len(frames)
    alignment = _alignment(inputs)
    scene_depth = _seed_alignment(inputs, track_c2w, depth_scale, alignment)
    log.info("incremental fit of %d frames from the %s track; scene depth %.3g (track units)", n, method, scene_depth)
    lost = int((state == LOST).sum())
    if lost:
        log.info("%d frames the track lost start from its motion-model guess; the fit poses them", lost)
    prior, conf = inputs.prior, inputs.confidence
    loop_inputs = LoopInputs(
        n_frames=n,
        width=frames.width,
        height=frames.height,
        K=K,
        read_frame=frames.read,
        prior=None if prior is None else prior.__getitem__,
        confidence=None if conf is None else conf.__getitem__,
        track_relative=relative,
        track_state=state,
        alignment=alignment,
        test=test,
        scene_depth=scene_depth,
    )
    loop = IncrementalFit(loop_inputs, config, device)
    tmp = out.with_name(out.name + ".tmp")
    if not resume:
        tmp.unlink(missing_ok=True)
    start = time.perf_counter()
    with resumable_artifact(out, STAGE, config, frames=frames, inputs=inputs.refs, schema_version=SCHEMA_VERSION) as (
        f,
        resumed,
    ):
        start_field, start_window = 0, None
        if resumed and "fields" in f and len(f["fields"]):
            start_field, start_window = _restore(f, loop)
            log.info("resuming at field %d (window %s)", start_field, start_window)
        elif "poses" not in f:
            _create_incremental_layout(f, n, frames, K, test, config.holdout)
        elapsed = float(f["fit"].attrs.get("wall_s", 0.0))

        def on_close(closed: ClosedField, loop: IncrementalFit, trainer: FieldTrainer) -> None:
            g = f.create_group(f"fields/{closed.index:03d}")
            closed.field.write(g)
            g.attrs["frames"] = np.asarray(closed.frames, np.int64)
            g.attrs["frame_range"] = np.asarray([closed.frames[0], closed.frames[-1] + 1], np.int64)
            g.attrs["next_window"] = np.asarray(closed.next_window, np.int64)
            for name, values in closed.log.items():
                g.create_dataset(f"log/{name}", data=np.asarray(values, np.float64))
            f["poses/c2w"][...] = np.where(loop.posed[:, None, None], loop.poses.matrices(), np.eye(4))
            f["fit/view_c2w"][...] = np.where(loop.posed[:, None, None], loop.view_poses(), np.eye(4))
            f["fit/posed"][...] = loop.posed
            f["fit/depth_alignment"][...] = np.nan_to_num(alignment.scale_shift, nan=0.0)
            if loop.appearance is not None:
                f["fit/appearance"][...] = loop.appearance.affine()
            # A frame in an overlap keeps the depth of its first field, the one its pose was refined with.
            fresh = [k for k in closed.frames if not f["fit/refined_depth"][k].any()]
            for k, d in loop.refined_depth(trainer, fresh).items():
                f["fit/refined_depth"][k] = d.astype(np.float16)
            f["fit"].attrs["wall_s"] = elapsed + time.perf_counter() - start
            f.flush()
            log.info(
                "field %d closed: frames %d-%d, centre %s",
                closed.index,
                closed.frames[0],
                closed.frames[-1],
                np.round(closed.field.centre.cpu().double().numpy(), 2).tolist(),
            )

        loop.run(start_field, start_window, on_close)
        n_fields = len(f["fields"])
        f["poses/registered"][...] = loop.posed
        f["fit"].attrs.update(
            {
                "mode": "incremental",
                "pose_source": f"track:{method}",
                "prior_model": inputs.prior_model,
                "n_fields": n_fields,
                "device": device,
                "wall_s": elapsed + time.perf_counter() - start,
                "peak_window": loop.peak_window,
            }
        )
        psnrs = _incremental_test_psnr(f, loop, frames, test, config.sampling)
        f["fit"].create_dataset("test_psnr", data=np.asarray(psnrs, np.float64)).attrs["frames"] = np.nonzero(test)[
            0
        ].astype(np.int64)
        log.info("%d fields; held-out PSNR %.2f dB", n_fields, float(np.mean(psnrs)) if psnrs else float("nan"))
    return out


def _seed_alignment(
    inputs: Inputs, track_c2w: np.ndarray, depth_scale: np.ndarray | None, alignment: DepthAlignment
) -> float:
    """Start each frame's prior alignment from the track (FBA's depth scale, else triangulation); return the
    scene's median depth in track units."""
    n = len(track_c2w)
    if inputs.prior is None:
        positions = track_c2w[:, :3, 3]
        return max(float(np.linalg.norm(positions[-1] - positions[0])) / 4, 1e-3)
    if depth_scale is not None:
        for k in range(n):
            alignment.set(k, float(depth_scale[k, 0]), float(depth_scale[k, 1]))
    else:
        images = {i: inputs.frames.read(i) for i in range(n)}
        scales = prior_scales(images, track_c2w, inputs.prior, inputs.confidence, inputs.intrinsics)
        fallback = float(np.median(list(scales.values()))) if scales else 1.0
        for k in range(n):
            alignment.set(k, 1.0 / scales.get(k, fallback))
    ab = alignment.scale_shift
    inv = ab[:, 0] * np.array([np.median(inputs.prior[k]) for k in range(n)]) + ab[:, 1]
    return float(np.median(1.0 / np.maximum(inv, 1e-9)))


def _create_incremental_layout(f, n: int, frames: FrameSet, K: Intrinsics, test: np.ndarray, holdout: int) -> None:
    poses = f.create_group("poses")
    ds = poses.create_dataset("c2w", data=np.repeat(np.eye(4)[None], n, 0))
    ds.attrs["convention"] = "camera-to-world, OpenCV camera axes (x right, y down, z forward)"
    ds.attrs["units"] = "the track's units (refined jointly with the fields)"
    poses.create_dataset("registered", data=np.zeros(n, bool))
    g = f.create_group("fit")
    g.create_dataset("posed", data=np.zeros(n, bool)).attrs["meaning"] = (
        "frames whose pose is final (their field closed)"
    )
    g.create_dataset("intrinsics", data=K.as_array()).attrs["order"] = "fx fy cx cy"
    g.create_dataset("test", data=test).attrs["meaning"] = (
        f"held out of photometric supervision: every {holdout}-th frame, frame 0 included"
    )
    g.create_dataset("view_c2w", data=np.repeat(np.eye(4)[None], n, 0)).attrs["meaning"] = (
        "the pose each frame is rendered from (camera-to-world, OpenCV axes, as /poses/c2w): a held-out frame's "
        "pose fitted to its frozen field by the photometric loss alone (for view metrics), else /poses/c2w"
    )
    g.create_dataset("depth_alignment", data=np.zeros((n, 2))).attrs["meaning"] = (
        "a, b: inverse depth in world units = a * prior + b"
    )
    g.create_dataset("appearance", data=np.repeat(IDENTITY[None], n, 0)).attrs["meaning"] = (
        "[A | b] per frame: the frame saw colour A c + b where the field renders c (colours in [0, 1]); "
        "identity where appearance was not learned (--no-appearance, frame 0)"
    )
    rd = g.create_dataset(
        "refined_depth",
        shape=(n, frames.height, frames.width),
        dtype=np.float16,
        chunks=(1, frames.height, frames.width),
        compression="gzip",
    )
    rd.attrs["units"] = "z-depth, world (track) units, rendered by the first field that covers the frame"


def _restore(f, loop: IncrementalFit) -> tuple[int, list[int]]:
    """Load a partial run's poses and alignment; return the next field's index and window."""
    last = sorted(f["fields"])[-1]
    posed = f["fit/posed"][()].astype(bool)
    c2w = f["poses/c2w"][()]
    view = f["fit/view_c2w"][()]
    for k in np.nonzero(posed)[0]:
        loop.poses.set(int(k), c2w[k])
        if loop.test[k]:
            loop.view_c2w[int(k)] = view[k]
    loop.posed[:] = posed
    loop.frozen[:] = posed
    saved = f["fit/depth_alignment"][()]
    loop.alignment.scale_shift[:] = np.where(saved[:, :1] == 0, np.nan, saved)  # a = 0 marks "never fitted"
    if loop.appearance is not None:
        loop.appearance.load(f["fit/appearance"][()])
    return int(last) + 1, [int(k) for k in f["fields"][last].attrs["next_window"]]


def _incremental_test_psnr(
    f, loop: IncrementalFit, frames: FrameSet, test: np.ndarray, sampling: SamplingConfig
) -> list[float]:
    """PSNR of each held-out frame (in frame order) rendered by the first field that covers it: the one its
    pose was fitted to, as ``dpsr render`` picks it."""
    psnrs: dict[int, float] = {}
    affine = None if loop.appearance is None else loop.appearance.affine()
    view = loop.view_poses()
    for key in sorted(f["fields"]):
        g = f["fields"][key]
        covered = [int(k) for k in g.attrs["frames"] if test[int(k)] and int(k) not in psnrs]
        if not covered:
            continue
        vm = VMField.read(g, loop.device)
        for k in covered:
            c2w = torch.as_tensor(view[k], dtype=torch.float32, device=loop.device)
            rgb = render_image(vm, loop.Kt, c2w, frames.width, frames.height, sampling)["rgb"].cpu().numpy()
            if affine is not None:
                rgb = apply_affine(rgb, affine[k])
            rgb = np.clip(rgb, 0, 1)
            psnrs[k] = psnr_from_mse(float(((rgb - frames.read_float(k)) ** 2).mean()))
            # Each view's chunks shade different numbers of samples and fragment the heap: untrimmed, the
            # held-out views of a 1,000-frame fit took its resident memory from 650 MB to 1.24 GB.
            trim_memory()
    return [psnrs[k] for k in sorted(psnrs)]
