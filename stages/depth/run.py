"""``dpsr depth``: a relative inverse-depth prior and its confidence for every frame.

Models: ``geometric`` (weight-free, the default) and the ViT family of :mod:`stages.depth.vit`
(``dpt-hybrid``, ``da2-vits``, ``da2-vitb``, ``da2-vitl``) from official checkpoints given with ``--weights`` or
found in ``$DPSR_WEIGHTS_DIR``. Nothing is ever downloaded.

Every frame's inverse depth is scaled so that its median is 1 (scale is per frame and arbitrary; later stages
fit their own scale and shift). The artifact is written frame by frame into ``OUT.tmp``: an interrupted run
resumes there, and a finished run with the same options on the same frames is not redone.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..common import progress
from ..common.artifacts import (
    InputRef,
    completed_frames,
    config_to_json,
    file_sha256,
    read_header,
    reserved,
    resumable_artifact,
    write_frame,
)
from ..common.device import available_cores, cpu_computes_bf16, resolve_device
from ..common.errors import ArtifactError, DpsrInputError
from ..common.frames import FrameOptions, FrameSet
from .geometric import GeometricConfig, GeometricDepth

log = logging.getLogger("dpsr")

STAGE = "depth"
SCHEMA_VERSION = 1
WEIGHTS_ENV = "DPSR_WEIGHTS_DIR"
GEOMETRIC = "geometric"
CARRY_CANDIDATES = 4  # recent measured frames a frame without parallax may take its depth from
# A worker predicts runs of consecutive frames, which share its cache of flows and features; at a run's edges
# some of that work is done twice, so runs are as long as the balance between workers allows.
MIN_RUN_FRAMES, MAX_RUN_FRAMES = 4, 32
# Written per frame, checksummed.
FRAME_DATASETS = ("inv_depth", "confidence", "low_parallax", "neighbour_offset", "propagated_from")


@dataclass
class DepthConfig:
    """Options of ``dpsr depth``.

    Attributes:
        model: ``geometric`` or a ViT model name (``dpt-hybrid``, ``da2-vits``, ``da2-vitb``, ``da2-vitl``).
        weights: the official checkpoint of a ViT model (else ``$DPSR_WEIGHTS_DIR/<its file name>``).
        frames: how frames are loaded.
        device: ``auto``, ``cpu`` or ``cuda``.
        batch_size: frames per network forward pass.
        bf16: run the network under bfloat16 autocast (faster on a CPU with bfloat16 in hardware).
        input_size: network input's shorter side in pixels (default: the model's own, 384 or 518).
        geometric: options of the geometric prior.
    """

    model: str = GEOMETRIC
    weights: Path | None = None
    frames: FrameOptions = field(default_factory=FrameOptions)
    device: str = "auto"
    batch_size: int = 4
    bf16: bool = False
    input_size: int | None = None
    geometric: GeometricConfig = field(default_factory=GeometricConfig)


def resolve_weights(model: str, weights: Path | None) -> Path:
    """The checkpoint for ViT ``model``: ``weights``, else ``$DPSR_WEIGHTS_DIR/<official file name>``."""
    from .vit import SPECS

    spec = SPECS[model]
    if weights is not None:
        return Path(weights)
    folder = os.environ.get(WEIGHTS_ENV)
    if folder and (Path(folder) / spec.weights_file).is_file():
        return Path(folder) / spec.weights_file
    raise DpsrInputError(
        f"--model {model} needs its weights {spec.weights_file}: pass --weights PATH or put it in ${WEIGHTS_ENV} "
        f"(nothing is downloaded); --model {GEOMETRIC} needs no weights"
    )


def _check(config: DepthConfig) -> None:
    from .vit import SPECS

    if config.model != GEOMETRIC and config.model not in SPECS:
        raise DpsrInputError(f"--model must be one of {', '.join([GEOMETRIC, *SPECS])}, got {config.model!r}")
    if config.model == GEOMETRIC and config.weights is not None:
        raise DpsrInputError("--weights was given but --model is geometric; name the network with --model")
    if config.batch_size < 1:
        raise DpsrInputError(f"--batch-size must be at least 1, got {config.batch_size}")
    if config.geometric.pose_rounds < 0:
        raise DpsrInputError(f"--pose-rounds must be 0 or more, got {config.geometric.pose_rounds}")
    if config.model == GEOMETRIC:
        if resolve_device(config.device, required=False) == "cuda" and config.device == "cuda":
            log.warning("--device cuda has no effect on the geometric prior, which runs on the CPU")
    else:
        device = resolve_device(config.device)  # refused here, before any work, when it cannot be had
        if config.bf16 and device == "cpu" and not cpu_computes_bf16():
            log.warning("--bf16: this CPU has no bfloat16 arithmetic in hardware; emulated, it is slower than float32")


def run(config: DepthConfig, frames_path: Path, out: Path, overwrite: bool = False, workers: int = 0) -> Path:
    """Compute the depth prior of the frames in ``frames_path`` into ``out``; return ``out``.

    Args:
        workers: processes computing the geometric prior (0: one per available core). The prior of a frame
            depends on the frames alone, so the artifact is the same for any number.
    """
    _check(config)
    if workers < 0:
        raise DpsrInputError(f"--workers must be 0 (one per core) or more, got {workers}")
    with reserved(Path(out)):
        return _run(config, frames_path, Path(out), overwrite, workers or available_cores())


def _run(config: DepthConfig, frames_path: Path, out: Path, overwrite: bool, workers: int) -> Path:
    frames = config.frames.load(frames_path)
    inputs: list[InputRef] = []
    weights_sha = ""
    if config.model != GEOMETRIC:
        weights = resolve_weights(config.model, config.weights)
        if not weights.is_file():
            raise DpsrInputError(f"weights file {weights} does not exist")
        weights_sha = file_sha256(weights)
        inputs.append(InputRef(str(weights), weights_sha, "weights"))
    elif frames.intrinsics_guessed:
        raise DpsrInputError(
            f"the geometric prior needs intrinsics, and none were found for {frames.source}: "
            "pass --intrinsics fx,fy,cx,cy or --fov DEG, or put an intrinsics.json beside the frames"
        )
    if out.exists() and not overwrite and _up_to_date(out, config, frames, inputs):
        log.info("%s is up to date (same options, same frames); --overwrite recomputes it", out)
        return out

    start = time.perf_counter()
    # Load (and so check) the network before any file is opened: a bad checkpoint leaves nothing behind.
    network = _load_network(config, weights) if config.model != GEOMETRIC else None
    n, h, w = len(frames), frames.height, frames.width
    with resumable_artifact(out, STAGE, config, frames=frames, inputs=inputs, schema_version=SCHEMA_VERSION) as (
        f,
        resumed,
    ):
        if not resumed:
            g = f.create_group("depth")
            chunk = (1, h, w)
            inv = g.create_dataset(
                "inv_depth", (n, h, w), np.float16, chunks=chunk, compression="gzip", compression_opts=4, shuffle=True
            )
            inv.attrs["units"] = "relative inverse depth (1 / scene unit); each frame scaled to median 1"
            conf = g.create_dataset(
                "confidence", (n, h, w), np.float16, chunks=chunk, compression="gzip", compression_opts=4, shuffle=True
            )
            conf.attrs["units"] = "[0, 1]; filled or unmeasured pixels get little or none"
            g.create_dataset("done", (n,), bool)
            g.create_dataset("checksum", (n,), np.uint32).attrs["meaning"] = (
                "CRC-32 of each done frame's stored data (checked on resume)"
            )
            g.create_dataset("low_parallax", (n,), bool)
            offsets = g.create_dataset("neighbour_offset", (n,), np.int16)
            offsets.attrs["units"] = (
                "frames: the farthest neighbour the geometric prior triangulated against (0: none, or a network prior)"
            )
            g.create_dataset("propagated_from", data=np.full(n, -1, np.int32)).attrs["meaning"] = (
                "the earlier frame whose measured depth a frame with no parallax of its own took (at a lower "
                "confidence); -1: the frame's own measurement (or none)"
            )
            g.attrs["model"] = config.model
            g.attrs["weights_sha256"] = weights_sha
            g.attrs["scale"] = "relative"
        g = f["depth"]
        todo = np.flatnonzero(~completed_frames(g, FRAME_DATASETS))
        if resumed:
            log.info("resuming %s: %d of %d frames left", out.name, len(todo), n)
        if config.model == GEOMETRIC:
            _geometric(config, frames, g, todo, workers)
        else:
            _network(config, frames, g, todo, *network)
        g.attrs["wall_s"] = float(g.attrs.get("wall_s", 0.0)) + time.perf_counter() - start
    return out


def _up_to_date(out: Path, config: DepthConfig, frames: FrameSet, inputs: list[InputRef]) -> bool:
    import json

    try:
        header = read_header(out)
    except ArtifactError:
        return False
    return (
        header.stage == STAGE
        and header.config == json.loads(config_to_json(config))
        and header.frames_fingerprint == frames.fingerprint
        and [i["sha256"] for i in header.inputs] == [i.sha256 for i in inputs]
    )


def _store(g, k: int, inv: np.ndarray, conf: np.ndarray, low_parallax: bool, offset: int = 0, source: int = -1) -> None:
    if not np.isfinite(inv).all():
        raise RuntimeError(f"depth of frame {k} is not finite")
    # What is done survives an interruption; what was being written when it came is redone.
    write_frame(
        g,
        k,
        inv_depth=inv,
        confidence=conf,
        low_parallax=low_parallax,
        neighbour_offset=offset,
        propagated_from=source,
    )


def _geometric(config: DepthConfig, frames: FrameSet, g, todo: np.ndarray, workers: int) -> None:
    cfg = config.geometric
    prior = GeometricDepth(frames, cfg)  # carries depth into frames without parallax, in order
    g.attrs["input_size"] = (frames.height, frames.width)
    reach = max((*cfg.search_offsets, cfg.max_offset))
    # The frames that measured their own depth most recently (on resume: among the frames already done).
    done = np.flatnonzero(g["done"][()] & ~g["low_parallax"][()])
    measured = [int(j) for j in done[done < todo[0]][-CARRY_CANDIDATES:]] if len(todo) else []
    flagged = searched = carried = 0
    predictions = _predictions(prior, todo.tolist(), workers)
    for k, inv, conf, low, offset in progress.track(predictions, "geometric depth", total=len(todo)):
        searched += offset > cfg.max_offset
        source = -1
        if not low:
            measured = (measured + [k])[-CARRY_CANDIDATES:]
        elif cfg.propagate:
            # Of the recent measurements in reach, the one whose carried depth is the most confident: the last
            # frame before a turn often measured its depth from little parallax.
            best = 0.0
            for j in (j for j in measured if k - j <= reach):
                found = prior.propagated(k, j, g["inv_depth"][j], g["confidence"][j])
                score = 0.0 if found is None else float(found[1].mean())
                if score > best:
                    (inv, conf), source, best = found, j, score
        flagged += low
        carried += source >= 0
        _store(g, k, inv, conf, low, offset, source)
    if searched:
        log.info(
            "%d frames took their depth from neighbours more than %d frames away (the near ones gave no parallax)",
            searched,
            cfg.max_offset,
        )
    if flagged:
        log.warning(
            "%d frames had no neighbour with enough parallax (near-pure rotation): %d took an earlier frame's "
            "depth at a lower confidence, %d are flat with zero confidence",
            flagged,
            carried,
            flagged - carried,
        )


Prediction = tuple[int, np.ndarray, np.ndarray, bool, int]  # frame, inverse depth, confidence, low parallax, offset


def _predictions(prior: GeometricDepth, todo: list[int], workers: int) -> Iterator[Prediction]:
    """The geometric prior of each frame in ``todo``, in order: from ``prior`` itself (whose flow cache the
    carried depth then shares), or from ``workers`` processes when there are enough frames to share (consecutive
    runs of frames, a bounded number of runs ahead of the one being stored)."""
    frames, cfg = prior.frames, prior.config
    run_frames = min(MAX_RUN_FRAMES, -(-len(todo) // (2 * workers)))
    if workers == 1 or run_frames < MIN_RUN_FRAMES:
        yield from ((k, *prior.predict(k)) for k in todo)
        return
    runs = [todo[i : i + run_frames] for i in range(0, len(todo), run_frames)]
    # spawn, not fork: a forked child would inherit OpenCV's and OpenBLAS's thread pools mid-state.
    context = multiprocessing.get_context("spawn")
    stop = context.Event()  # set when the stored frames end early (an error, Ctrl-C): workers stop between frames
    with _single_threaded_children():
        pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=(frames, cfg, stop))
        try:
            pending: deque[Future] = deque()
            for frames_of_run in runs:
                pending.append(pool.submit(_predict_run, frames_of_run))
                if len(pending) > 2 * workers:
                    yield from pending.popleft().result()
            while pending:
                yield from pending.popleft().result()
        finally:
            stop.set()
            pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def _single_threaded_children():
    """Child processes started meanwhile run OpenBLAS and OpenMP on one thread each: one process per core is
    the parallelism, and their libraries' own threads would only compete for the same cores."""
    names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {name: os.environ.get(name) for name in names}
    os.environ.update(dict.fromkeys(names, "1"))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


_worker_prior: GeometricDepth | None = None  # a worker process's own prior, with its own caches
_worker_stop = None  # the main process's stop event


def _start_worker(frames: FrameSet, cfg: GeometricConfig, stop) -> None:
    global _worker_prior, _worker_stop
    # Ctrl-C reaches the whole process group: the main process answers it (one line, exit 130) and stops the
    # pool; a worker's own KeyboardInterrupt would only print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads measured slower here, not faster
    _worker_prior, _worker_stop = GeometricDepth(frames, cfg), stop


def _predict_run(todo: list[int]) -> list[Prediction]:
    assert _worker_prior is not None and _worker_stop is not None
    predictions = []
    for k in todo:
        if _worker_stop.is_set():  # nothing more of this run will be stored
            break
        predictions.append((k, *_worker_prior.predict(k)))
    return predictions


def _load_network(config: DepthConfig, weights: Path):
    from .vit import SPECS, load_model

    device = resolve_device(config.device)
    return load_model(SPECS[config.model], weights).to(device), device


def _network(config: DepthConfig, frames: FrameSet, g, todo: np.ndarray, model, device: str) -> None:
    import torch
    import torch.nn.functional as F

    from .vit import SPECS, preprocess

    spec = SPECS[config.model]
    autocast = torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=config.bf16)
    batches = [todo[i : i + config.batch_size] for i in range(0, len(todo), config.batch_size)]
    for batch in progress.track(batches, f"{config.model} depth", total=len(batches)):
        rgb = torch.from_numpy(np.stack([frames.read_float(int(k)) for k in batch])).permute(0, 3, 1, 2)
        x = preprocess(rgb, spec, config.input_size).to(device)
        g.attrs["input_size"] = tuple(x.shape[-2:])
        with torch.no_grad(), autocast:
            pred = model(x).float()
        pred = F.interpolate(pred[:, None], size=(frames.height, frames.width), mode="bilinear", align_corners=False)[
            :, 0
        ]
        for k, inv in zip(batch, pred.clamp_min(0).cpu().numpy()):
            median = float(np.median(inv[inv > 0])) if (inv > 0).any() else 1.0
            _store(g, int(k), inv / median, (inv > 0).astype(np.float32), False)
