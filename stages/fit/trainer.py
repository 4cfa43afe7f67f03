"""Training one local field on a set of frames: the core that the incremental loop schedules.

A :class:`FieldTrainer` owns one :class:`~stages.common.radiance.field.VMField`, its optimiser and its
resolution / occupancy schedule. It draws ray batches from frames held in a :class:`FrameStore`, with
cameras from a :class:`PoseSet` (fixed, or refined jointly), and fits each frame's depth-prior alignment
from the field's own rendered depth as it goes.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch

from ..common.geometry import orthonormalize
from ..common.lie_torch import se3_exp
from ..common.radiance.appearance import FrameAppearance
from ..common.radiance.field import VMField, resolution_schedule
from ..common.radiance.rays import camera_rays
from ..common.radiance.volume import SamplingConfig, render_rays
from .losses import normalised_depth_loss, photometric_loss, psnr_from_mse


@dataclass
class FieldTrainingConfig:
    """Optimisation schedule of one field.

    Attributes:
        iters: optimiser steps.
        rays: rays per step.
        frames_per_batch: frames each step draws its rays from (the depth loss normalises per frame).
        lr_factors, lr_network: Adam learning rates of the VM factors and of the basis + shader.
        lr_decay: learning rates fall exponentially to this fraction of their start over ``iters`` (then stay).
        start_res: voxels per axis at the start (64 means 64^3 voxels' worth; at most ``final_res``).
        final_res: voxels per axis after the last upsampling.
        upsample_at: fractions of ``iters`` at which the factors are upsampled (log-spaced voxel counts).
        occupancy_at: fractions of ``iters`` at which the occupancy mask is recomputed.
        photometric_weight, depth_weight: lambda_1 and lambda_2 of the paper.
        depth_decay: L_d's weight falls exponentially to this fraction of ``depth_weight`` over ``iters``: the
            prior shapes a young field, the images finish it (LocalRF weighs its regularisers with the learning
            rates' decay; this falls faster, as measured in docs/fit.md).
        tv_weight, l1_weight: total-variation and L1 regularisers of the density factors.
        prior_confidence: prior pixels below this confidence do not guide samples, and weigh in L_d only by
            their share of it (a hole-filled pixel at 0.05: 1/6): on an untextured face nothing else places
            the surface (docs/fit.md).
        align_every: steps between refits of the per-frame prior alignment.
        align_start: fraction of ``iters`` before which the alignment is not refitted (the field's depth is
            not yet worth fitting to; frames keep the alignment they started with).
    """

    iters: int = 1000
    rays: int = 2048
    frames_per_batch: int = 8
    lr_factors: float = 0.02
    lr_network: float = 1e-3
    lr_decay: float = 0.1
    start_res: int = 64
    final_res: int = 128
    upsample_at: tuple[float, ...] = (0.1, 0.2, 0.35, 0.5)
    occupancy_at: tuple[float, ...] = (0.15, 0.3, 0.5)
    photometric_weight: float = 0.25
    depth_weight: float = 0.1
    depth_decay: float = 0.01
    tv_weight: float = 0.05
    l1_weight: float = 1e-4
    prior_confidence: float = 0.3
    align_every: int = 100
    align_start: float = 0.3


class FrameStore:
    """Frames held in memory for training: colours, prior inverse depth and its confidence, by frame index."""

    def __init__(self, width: int, height: int, device: str = "cpu") -> None:
        self.width, self.height, self.device = width, height, device
        self.rgb: dict[int, torch.Tensor] = {}
        self.prior: dict[int, torch.Tensor] = {}
        self.confidence: dict[int, torch.Tensor] = {}

    def add(self, index: int, rgb: np.ndarray, prior_inv: np.ndarray | None, confidence: np.ndarray | None) -> None:
        """Hold frame ``index``: ``rgb [H, W, 3]`` uint8, prior inverse depth and confidence ``[H, W]`` (or None)."""
        self.rgb[index] = torch.from_numpy(rgb.reshape(-1, 3)).to(self.device)
        if prior_inv is not None and confidence is not None:
            self.prior[index] = torch.from_numpy(prior_inv.reshape(-1).astype(np.float32)).to(self.device)
            self.confidence[index] = torch.from_numpy(confidence.reshape(-1).astype(np.float32)).to(self.device)

    def release(self, index: int) -> None:
        """Forget frame ``index``."""
        for store in (self.rgb, self.prior, self.confidence):
            store.pop(index, None)

    def __contains__(self, index: int) -> bool:
        return index in self.rgb

    @property
    def indices(self) -> list[int]:
        return sorted(self.rgb)


class PoseSet(torch.nn.Module):
    """Camera-to-world poses as a fixed base times a learnable twist: ``c2w_k = base_k exp([rho_k, omega_k])``.

    Translation (``rho``) and rotation (``omega``) are separate parameters, so they can have their own
    learning rates; both start at zero and are frozen (``requires_grad = False``) for fixed poses.
    """

    def __init__(self, c2w: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("base", torch.as_tensor(np.asarray(c2w), dtype=torch.float32).clone())
        self.rho = torch.nn.Parameter(torch.zeros(len(c2w), 3))
        self.omega = torch.nn.Parameter(torch.zeros(len(c2w), 3))
        self._span: tuple[int, torch.Tensor] | None = None

    @contextlib.contextmanager
    def evaluated_once(self, first: int, stop: int) -> Iterator[None]:
        """Within, the poses of frames ``first .. stop - 1`` come from one exponential (and one backward) over
        that span, instead of one per call: an optimiser step makes half a dozen calls, each a few dozen tiny
        ops. Leave before the twists change."""
        first, stop = max(first, 0), min(stop, len(self.base))
        self._span = (first, self._composed(slice(first, stop)))
        try:
            yield
        finally:
            self._span = None

    def forward(self, index: torch.Tensor) -> torch.Tensor:
        if self._span is not None:
            first, span = self._span
            local = index - first
            if bool(((local >= 0) & (local < len(span))).all()):
                return span[local]
        # A batch names each of its few frames once per ray: take each frame's exponential once.
        frames, of_frame = torch.unique(index, return_inverse=True)
        return self._composed(frames)[of_frame]

    def _composed(self, frames: torch.Tensor | slice) -> torch.Tensor:
        """``base_k exp([rho_k, omega_k])`` of ``frames``."""
        return self.base[frames] @ se3_exp(torch.cat([self.rho[frames], self.omega[frames]], -1))

    def freeze(self) -> PoseSet:
        self.rho.requires_grad_(False)
        self.omega.requires_grad_(False)
        return self

    @torch.no_grad()
    def set(self, index: int, c2w: np.ndarray) -> None:
        """Make frame ``index``'s pose exactly ``c2w`` (twist reset to zero)."""
        self.base[index] = torch.as_tensor(c2w, dtype=torch.float32)
        self.rho[index] = 0
        self.omega[index] = 0

    def matrices_of(self, index: list[int]) -> np.ndarray:
        """Current poses of frames ``index`` as rigid float64 ``[len, 4, 4]`` (float32 products re-orthonormalised)."""
        with torch.no_grad():
            c2w = self(torch.as_tensor(index, device=self.base.device)).double().cpu().numpy()
        if not np.isfinite(c2w).all():
            bad = [index[i] for i in np.nonzero(~np.isfinite(c2w).all(axis=(1, 2)))[0][:3]]
            raise FloatingPointError(f"pose optimisation diverged: non-finite pose for frame(s) {bad}")
        return orthonormalize(c2w)

    def matrices(self) -> np.ndarray:
        """All current poses as rigid float64 ``[N, 4, 4]``."""
        return self.matrices_of(list(range(len(self.base))))


class DepthAlignment:
    """Per-frame affine alignment of the prior's inverse depth to the field's: ``inv = a * prior + b``.

    Fitted by Huber-weighted least squares on rays whose rendered depth is settled (high accumulation) and
    whose prior is confident, from the batches the training already renders. ``shift`` says whether the prior
    has an unknown shift (network priors); without one ``b`` stays 0, and L_d forgives the prior a scale only.
    """

    def __init__(self, n_frames: int, shift: bool, min_rays: int = 64) -> None:
        self.scale_shift = np.full((n_frames, 2), np.nan)
        self.shift = shift
        self.min_rays = min_rays
        self._samples: dict[int, list[np.ndarray]] = {}

    def set(self, index: int, a: float, b: float = 0.0) -> None:
        self.scale_shift[index] = (a, b)

    def known(self, index: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(np.isfinite(self.scale_shift[index.cpu().numpy(), 0])).to(index.device)

    def aligned_inverse(self, index: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        ab = torch.from_numpy(self.scale_shift[index.cpu().numpy()]).float().to(prior.device)
        return ab[:, 0] * prior + ab[:, 1]

    def observe(self, index: np.ndarray, prior: np.ndarray, rendered_inv: np.ndarray) -> None:
        for k in np.unique(index):
            sel = index == k
            self._samples.setdefault(int(k), []).append(np.stack([prior[sel], rendered_inv[sel]], -1))

    def refit(self) -> None:
        """Refit every observed frame with enough rays, then forget the observations."""
        for k, chunks in self._samples.items():
            data = np.concatenate(chunks)
            if len(data) < self.min_rays:
                continue
            x, y = data[:, 0], data[:, 1]
            A = np.stack([x, np.ones_like(x)], -1) if self.shift else x[:, None]
            w = np.ones_like(x)
            for _ in range(4):
                sw = np.sqrt(w)
                coef = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
                r = np.abs(A @ coef - y) / max(float(np.median(np.abs(y))), 1e-9)
                w = np.where(r < 0.1, 1.0, 0.1 / np.maximum(r, 1e-12))
            a, b = (coef[0], coef[1]) if self.shift else (coef[0], 0.0)
            if a > 0:
                self.scale_shift[k] = (a, b)
        self.forget()

    def forget(self) -> None:
        """Drop the observations gathered so far."""
        self._samples.clear()


@dataclass
class StepLog:
    """Loss curves, one entry per logged step."""

    step: list[int] = field(default_factory=list)
    total: list[float] = field(default_factory=list)
    photometric: list[float] = field(default_factory=list)
    depth: list[float] = field(default_factory=list)
    psnr: list[float] = field(default_factory=list)

    def add(self, step: int, losses: dict[str, float]) -> None:
        self.step.append(step)
        for name in ("total", "photometric", "depth", "psnr"):
            getattr(self, name).append(losses.get(name, float("nan")))


class FieldTrainer:
    """Trains one field on frames of a :class:`FrameStore`.

    Args:
        field: the field (its centre and radius set).
        poses: cameras of every frame; their twists are optimised when ``pose_lr`` is given.
        intrinsics: ``fx, fy, cx, cy`` at the store's resolution.
        store: the frames.
        alignment: per-frame prior alignment (shared across fields: it is a property of the frames).
        spec: schedule; sampling: ray sampling.
        generator: numpy generator for ray selection.
        appearance: per-frame colour transforms applied to the rendered colours before the photometric loss
            (the caller optimises them); None renders the field's colours as they are.
    """

    def __init__(
        self,
        field: VMField,
        poses: PoseSet,
        intrinsics: np.ndarray,
        store: FrameStore,
        alignment: DepthAlignment,
        spec: FieldTrainingConfig,
        sampling: SamplingConfig,
        generator: np.random.Generator,
        use_depth_guide: bool = True,
        appearance: FrameAppearance | None = None,
    ) -> None:
        self.field, self.poses, self.store, self.alignment = field, poses, store, alignment
        self.appearance = appearance
        self.spec, self.sampling = spec, sampling
        self.K = torch.as_tensor(np.asarray(intrinsics, np.float32), device=store.device)
        self.rng = generator
        self.use_depth_guide = use_depth_guide
        self.step_count = 0
        self.log = StepLog()
        self.upsample_steps = {
            max(1, int(round(f * spec.iters))): n
            for f, n in zip(
                spec.upsample_at,
                resolution_schedule(min(spec.start_res, spec.final_res) ** 3, spec.final_res, len(spec.upsample_at)),
            )
        }
        self.occupancy_steps = {max(1, int(round(f * spec.iters))) for f in spec.occupancy_at}
        self._make_optimizer()

    def _make_optimizer(self) -> None:
        scale = self.spec.lr_decay ** (self.step_count / max(self.spec.iters, 1))
        factors, network = list(self.field.factor_parameters()), list(self.field.network_parameters())
        # One kernel a step for every tensor, where torch has it (CPU, CUDA): on the CPU several times faster than
        # the loop over tensors for a field's factors, and the same up to float rounding.
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point for p in factors + network)
        self.optimizer = torch.optim.Adam(
            [
                {
                    "params": factors,
                    "lr": self.spec.lr_factors * scale,
                    "base": self.spec.lr_factors,
                },
                {
                    "params": network,
                    "lr": self.spec.lr_network * scale,
                    "base": self.spec.lr_network,
                },
            ],
            betas=(0.9, 0.999),
            fused=fused,
        )

    def sample_batch(self, frames: list[int], recent: list[int]) -> dict[str, torch.Tensor]:
        """Random rays of ``frames`` (every frame of ``recent`` among them), with their targets and priors."""
        spec, store = self.spec, self.store
        per_frame = max(1, spec.rays // spec.frames_per_batch)
        recent = recent[: spec.frames_per_batch]
        others = self.rng.choice(
            frames, size=spec.frames_per_batch - len(recent), replace=len(frames) < spec.frames_per_batch
        )
        chosen = np.concatenate([np.asarray(recent, dtype=np.int64), others.astype(np.int64)])
        pixels = self.rng.integers(0, store.width * store.height, size=(len(chosen), per_frame))
        device = store.device
        index = torch.from_numpy(np.repeat(chosen, per_frame)).to(device)
        rows = torch.from_numpy(pixels).to(device)
        pix = rows.reshape(-1)

        def gather(per_frame_values: dict[int, torch.Tensor]) -> torch.Tensor:
            return torch.cat([per_frame_values[int(k)][row] for k, row in zip(chosen, rows)])

        rgb = gather(store.rgb).float() / 255.0
        uv = torch.stack([pix % store.width, pix // store.width], -1).float() + 0.5
        batch = {"index": index, "pixel": pix, "uv": uv, "rgb": rgb, "shape": torch.tensor([len(chosen), per_frame])}
        if all(int(k) in store.prior for k in chosen):
            batch["prior"] = gather(store.prior)
            batch["confidence"] = gather(store.confidence)
        return batch

    def _guide(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """Aligned prior depth where the prior is confident and aligned; NaN elsewhere (the field guides itself)."""
        if not self.use_depth_guide or "prior" not in batch:
            return None
        inv = self.alignment.aligned_inverse(batch["index"], batch["prior"])
        usable = (batch["confidence"] >= self.spec.prior_confidence) & (inv > 0) & self.alignment.known(batch["index"])
        return torch.where(usable, 1 / inv.clamp_min(1e-9), torch.full_like(inv, float("nan")))

    def _schedule(self) -> None:
        if self.step_count in self.upsample_steps:
            self.field.upsample(self.upsample_steps[self.step_count])
            self._make_optimizer()
        if self.step_count in self.occupancy_steps:
            self.field.update_occupancy()

    def render_batch(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Render a batch from :meth:`sample_batch` with the current poses and field."""
        c2w = self.poses(batch["index"])
        origins, dirs = camera_rays(self.K, c2w, batch["uv"])
        return render_rays(self.field, origins, dirs, self.sampling, guide=self._guide(batch), training=True)

    def seen_colours(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The rendered colours as each ray's frame saw them (through its appearance, when there is one)."""
        return out["rgb"] if self.appearance is None else self.appearance(out["rgb"], batch["index"])

    def step(self, frames: list[int], extra_loss=None, recent: list[int] = ()) -> dict[str, float]:
        """One optimiser step on rays from ``frames``, always including the frames in ``recent``.

        ``extra_loss(batch, out, losses)`` adds terms (the incremental loop's flow and FBA losses); the
        caller steps the optimiser of whatever else it lets the loss reach (poses).
        """
        spec = self.spec
        self.step_count += 1
        self._schedule()
        progress = min(self.step_count / max(spec.iters, 1), 1.0)
        scale = spec.lr_decay**progress
        for group in self.optimizer.param_groups:
            group["lr"] = group["base"] * scale
        batch = self.sample_batch(frames, list(recent))
        out = self.render_batch(batch)
        photo = photometric_loss(self.seen_colours(out, batch), batch["rgb"])
        loss = spec.photometric_weight * photo
        losses = {"photometric": float(photo.detach()), "psnr": psnr_from_mse(float(photo.detach()))}
        rendered_inv = 1 / out["depth"].clamp_min(1e-6)
        if "prior" in batch:
            shape = tuple(batch["shape"].tolist())
            confident = (batch["confidence"] >= spec.prior_confidence).reshape(shape)
            if spec.depth_weight > 0:
                weight = (batch["confidence"] / spec.prior_confidence).clamp(0.0, 1.0).reshape(shape)
                depth = normalised_depth_loss(
                    rendered_inv.reshape(shape), batch["prior"].reshape(shape), weight, shift=self.alignment.shift
                )
                loss = loss + spec.depth_weight * spec.depth_decay**progress * depth
                losses["depth"] = float(depth.detach())
            settled = (out["acc"] > 0.9) & confident.reshape(-1)
            self.alignment.observe(
                batch["index"][settled].cpu().numpy(),
                batch["prior"][settled].cpu().numpy(),
                rendered_inv[settled].detach().cpu().numpy(),
            )
        if spec.tv_weight > 0 or spec.l1_weight > 0:
            tv, l1 = self.field.density_regularisers()
            loss = loss + spec.tv_weight * tv + spec.l1_weight * l1
        if extra_loss is not None:
            loss = loss + extra_loss(batch, out, losses)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        losses["total"] = float(loss.detach())
        if self.step_count % spec.align_every == 0:
            if self.step_count >= spec.align_start * spec.iters:
                self.alignment.refit()
            else:
                self.alignment.forget()
        if self.step_count % 10 == 0 or self.step_count == 1:
            self.log.add(self.step_count, losses)
        return losses
