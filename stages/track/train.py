"""``dpsr train-fba``: train the FBA feature UNet with the FBA loss through unrolled Levenberg-Marquardt.

Training pairs come from ``dpsr synth`` scenes (varied layouts, textures, lighting and exposure drift) or from
TUM-style folders with ground-truth poses and depth. Points are back-projected with the ground-truth depth,
the start pose is the true relative pose perturbed, and the loss is the coarse-to-fine Huber reprojection
error between points moved by each level's estimate and by the true pose. Ground truth is used here only;
``dpsr track`` never sees it.
"""

from __future__ import annotations

import hashlib
import logging
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..common import progress
from ..common.camera import backproject, project
from ..common.datasets import load_ground_truth
from ..common.errors import DpsrInputError
from ..common.frames import FrameOptions, FrameSet
from ..common.geometry import invert_pose, pixel_centres
from ..common.lie_torch import se3_exp
from .config import LMConfig
from .fba import align, prepare, sample, select_points
from .features import UNetFeatures

log = logging.getLogger("dpsr")


@dataclass
class TrainConfig:
    """Options of ``dpsr train-fba``.

    Attributes:
        scenes: synthetic scene kinds rendered for training (one scene per kind and seed).
        scenes_per_kind: scenes of each kind.
        frames: frames per scene; width, height: their size.
        step_m: metres walked between frames.
        steps: optimiser steps (one pair each); lr: Adam learning rate.
        max_rotation_deg, max_translation: the start pose's perturbation (translation as a share of the
            median depth), drawn uniformly up to these.
        points: points per pair; unrolled: LM iterations per level during training.
        seed: seeds data, perturbations and initialisation.
    """

    scenes: tuple[str, ...] = ("corridor", "rooms", "outdoor")
    scenes_per_kind: int = 2
    frames: int = 60
    width: int = 160
    height: int = 120
    step_m: float = 0.15
    steps: int = 1500
    lr: float = 1e-3
    max_rotation_deg: float = 12.0
    max_translation: float = 0.25
    points: int = 256
    unrolled: tuple[int, int, int] = (4, 4, 4)
    seed: int = 0


@dataclass
class PairSource:
    frames: FrameSet
    c2w: np.ndarray
    depth: list[np.ndarray]


def _sources(config: TrainConfig, data: list[Path], work: Path) -> list[PairSource]:
    from ..synth.run import SynthConfig
    from ..synth.run import run as synth

    folders = list(data)
    if not folders:
        seed = config.seed
        for kind in config.scenes:
            for _ in range(config.scenes_per_kind):
                seed += 1
                cfg = SynthConfig(
                    scene=kind,
                    frames=config.frames,
                    width=config.width,
                    height=config.height,
                    seed=seed,
                    distance=config.frames * config.step_m,
                    exposure_drift=0.1,
                )
                folders.append(synth(cfg, work / f"{kind}_{seed}"))
    sources = []
    for folder in folders:
        frames = FrameOptions(size=(config.width, config.height)).load(folder)
        gt = load_ground_truth(folder)
        idx = gt.match(frames.names)
        if (idx < 0).any() or any(gt.depth_m(int(i)) is None for i in idx[:1]):
            raise DpsrInputError(f"training folder {folder} needs a ground-truth pose and depth for every frame")
        depth = []
        for i in idx:
            d = gt.depth_m(int(i))
            if d.shape != (frames.height, frames.width):
                import cv2

                d = cv2.resize(d, (frames.width, frames.height), interpolation=cv2.INTER_NEAREST)
            depth.append(d)
        sources.append(PairSource(frames, gt.c2w[idx], depth))
    return sources


def make_pair(source: PairSource, rng: np.random.Generator, config: TrainConfig, max_gap: int = 3):
    """One training or evaluation pair: images, points of frame a, true and perturbed relative poses."""
    n = len(source.frames)
    gap = int(rng.integers(1, max_gap + 1)) * (1 if rng.random() < 0.7 else -1)
    a = int(rng.integers(max(0, -gap), min(n, n - gap)))
    b = a + gap
    img_a, img_b = source.frames.read_float(a), source.frames.read_float(b)
    depth = source.depth[a]
    rc = select_points(img_a, depth > 0, config.points)
    K = source.frames.intrinsics
    uv = pixel_centres(source.frames.width, source.frames.height)[rc[:, 0], rc[:, 1]]
    points = backproject(uv, depth[rc[:, 0], rc[:, 1]], K)
    T_true = invert_pose(source.c2w[b]) @ source.c2w[a]
    axis, tdir = rng.normal(size=3), rng.normal(size=3)
    angle = np.deg2rad(rng.uniform(0, config.max_rotation_deg))
    shift = rng.uniform(0, config.max_translation) * float(np.median(depth[depth > 0]))
    noise = np.r_[tdir / np.linalg.norm(tdir) * shift, axis / np.linalg.norm(axis) * angle]
    T0 = se3_exp(torch.tensor(noise, dtype=torch.float32)) @ torch.tensor(T_true, dtype=torch.float32)
    to = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    images = torch.from_numpy(np.stack([img_a, img_b])).permute(0, 3, 1, 2)
    return images, to(uv), to(points), to(T_true), T0, to(K.as_array())


def align_pair(features, images, uv, points, T0, K, size, lm: LMConfig, differentiable: bool = False):
    """Run FBA on one pair with the given feature extractor."""
    levels = features(images)
    la = [type(level)(level.features[:1], level.confidence[:1], level.stride) for level in levels]
    lb = [type(level)(level.features[1:], level.confidence[1:], level.stride) for level in levels]
    refs = [sample(level.features[0], uv, *size) for level in la]
    confs = [sample(level.confidence[0], uv, *size)[:, 0] for level in la]
    return align(points, refs, confs, prepare(lb), K, size, T0, lm, differentiable=differentiable)


def reprojection_error(T: torch.Tensor, T_true: torch.Tensor, points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Per point, pixels between the point moved by ``T`` and by ``T_true``."""
    est = project(points @ T[:3, :3].T + T[:3, 3], K)[0]
    ref = project(points @ T_true[:3, :3].T + T_true[:3, 3], K)[0]
    return (est - ref).norm(dim=-1)


def train(config: TrainConfig, out: Path, data: list[Path] | None = None) -> Path:
    """Train the UNet and save it to ``out`` (with its config and training recipe); return ``out``."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    lm = LMConfig(iterations=config.unrolled)
    with tempfile.TemporaryDirectory(prefix="dpsr-train-") as tmp:
        sources = _sources(config, data or [], Path(tmp))
        model = UNetFeatures()
        opt = torch.optim.Adam(model.parameters(), lr=config.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.steps)
        size = (config.width, config.height)
        start, running = time.perf_counter(), []
        for step in progress.track(range(config.steps), "training FBA features"):
            source = sources[int(rng.integers(len(sources)))]
            images, uv, points, T_true, T0, K = make_pair(source, rng, config)
            result = align_pair(model, images, uv, points, T0, K, size, lm, differentiable=True)
            losses = [
                F.huber_loss(
                    reprojection_error(T, T_true, points, K).clamp(max=30.0), torch.zeros(len(points)), delta=1.0
                )
                for T in result.per_level
            ]
            loss = sum(losses) / len(losses)
            if not torch.isfinite(loss):
                continue  # a singular unrolled step; skip the pair
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            running.append(float(loss.detach()))
            if (step + 1) % 100 == 0:
                log.info("step %d: loss %.3f", step + 1, float(np.mean(running[-100:])))
        wall = time.perf_counter() - start
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "train_config": _plain(asdict(config)),
        "wall_s": wall,
        "final_loss": float(np.mean(running[-100:])) if running else None,
    }
    torch.save({"model": model.state_dict(), "config": {}, "meta": meta}, out)
    log.info("saved %s (sha256 %s) after %.0f s", out, hashlib.sha256(out.read_bytes()).hexdigest(), wall)
    return out


def _plain(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def success_rate(features, pairs, lm: LMConfig, size: tuple[int, int], threshold_px: float = 1.0) -> float:
    """Share of pairs whose final mean reprojection error against the true pose is below ``threshold_px``."""
    hits = 0
    with torch.no_grad():
        for images, uv, points, T_true, T0, K in pairs:
            result = align_pair(features, images, uv, points, T0, K, size, lm)
            hits += float(reprojection_error(result.T, T_true, points, K).median()) < threshold_px
    return hits / len(pairs)
