"""Incremental joint learning (the paper's Algorithm 1): a chain of local fields over a sliding window.

1. A field is centred at the first camera and trained on the first ``init_frames`` frames.
2. Frames are appended one at a time. A new frame's pose starts as the refined previous pose composed with
   the tracker's relative motion; then ``iters_per_frame`` steps refine the field and every open pose of
   the window together. Each step's rays always include the newest frames.
3. When the newest camera is farther than ``max_drift`` field units from the field's centre, or the window
   holds ``max_window`` frames, the window is refined for ``refine_iters``, the field and its poses freeze,
   the field is written to the artifact, and a new field starts at the last pose, keeping the last
   ``overlap`` frames (frozen poses, as anchors). Frames no open window needs are released.

The loss is ``l1 L_p + l2 L_d + l3 L_FBA + l4 L_fa + l5 L_fb``: photometric, normalised depth (both from
:mod:`.trainer`), the FBA consistency term and forward / backward induced-flow terms (:mod:`.losses`).

Held-out frames (every ``holdout``-th) never give photometric supervision to a field, nor do they steer the
trajectory: their pose in it is the chain's (the last train frame's refined pose composed with the tracker's
relative motions). For view metrics, once their field is frozen, a copy of that pose (a view pose) is optimised
against the field with the photometric loss alone (LocalRF's protocol), so held-out PSNR measures the
representation rather than the pose error.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..common import progress
from ..common.artifacts import LOST, ROTATION_ONLY
from ..common.camera import backproject
from ..common.device import trim_memory
from ..common.flow import DenseFlow, forward_backward_error
from ..common.geometry import Intrinsics, invert_pose, pixel_centres
from ..common.radiance.appearance import FrameAppearance
from ..common.radiance.field import VMField
from ..common.radiance.volume import render_image
from .losses import fba_consistency_loss, induced_flow_loss, photometric_loss
from .trainer import DepthAlignment, FieldTrainer, FieldTrainingConfig, FrameStore, PoseSet

if TYPE_CHECKING:
    from .run import FitConfig  # run imports this module; the type is only named here

log = logging.getLogger("dpsr")

# Pose gradients make each step's working set larger than a fixed-pose fit's (about 1.7 GB at 2048 rays), and
# its masked tensors change size every step. Trimming the heap every 25 steps held a 14-frame field's peak RSS
# at 2.7 GB, against 3.8-4.0 GB at every 100 steps, for 3 % more time (every step: 1.8 GB, 35 % more time).
TRIM_EVERY = 25


@dataclass
class IncrementalConfig:
    """Schedule and losses of the incremental loop.

    Attributes:
        init_frames: frames the first window starts with.
        init_iters: steps on the first window (and on each new field's overlap frames) before appending.
        iters_per_frame: steps after each appended frame (K).
        refine_iters: steps refining a window before its field freezes.
        max_drift: a new field starts when the newest camera is this far from the centre (field units).
        max_window: ... or when the window holds this many frames.
        overlap: frames a new field keeps from the previous one.
        radius_scale: a field's radius is this times the scene's median depth (world units per field unit).
        lr_rotation, lr_translation: Adam learning rates of the pose twists (a tenth of the paper's 5e-3, 5e-4:
            Adam moves a twist by about its rate a step, and the paper's rotation rate is 0.29 degrees, more than
            a good track's error; docs/fit.md).
        pose_lr_decay: pose learning rates fall to this fraction over a field's expected life.
        fba_weight, flow_weight: lambda_3 and lambda_4 = lambda_5.
        flow_pixels: rays per step that enter the flow losses (a subset of the batch).
        fba_points: points per frame pair in L_FBA.
        single_field: never open a second field (the paper's "w/o ISR").
        refine_poses: refine the train poses jointly with the fields; off keeps the track's poses (held-out
            poses are still fitted to their frozen field).
        test_pose_iters: steps optimising each held-out pose against its frozen field.
        appearance: learn a colour transform per frame (exposure, white balance): a train frame's with the
            field, a held-out frame's with its pose; off renders every frame with the field's colours. Off by
            default: on a corridor without exposure changes it cost 0.8 dB held out (docs/fit.md).
        lr_appearance: Adam learning rate of the transforms.
        appearance_weight: weight of their squared distance from the identity.
    """

    init_frames: int = 5
    init_iters: int = 100
    iters_per_frame: int = 30
    refine_iters: int = 100
    max_drift: float = 1.0
    max_window: int = 30
    overlap: int = 5
    radius_scale: float = 1.0
    lr_rotation: float = 5e-4
    lr_translation: float = 5e-5
    pose_lr_decay: float = 0.1
    fba_weight: float = 1.0
    flow_weight: float = 1.0
    flow_pixels: int = 512
    fba_points: int = 64
    single_field: bool = False
    refine_poses: bool = True
    test_pose_iters: int = 40
    appearance: bool = False
    lr_appearance: float = 1e-3
    appearance_weight: float = 0.01


@dataclass
class ClosedField:
    """What the loop reports when a field freezes (the caller writes it)."""

    index: int
    field: VMField
    frames: list[int]  # every frame the field covers (train and held out), in order
    next_window: list[int]
    log: dict[str, list[float]]


@dataclass
class LoopInputs:
    """What the loop reads of the frames, and what the track and the prior give it.

    Attributes:
        n_frames, width, height, K: the frames' count, working size and intrinsics.
        read_frame: ``index -> uint8 RGB [H, W, 3]``; frames are read when they enter a window.
        prior, confidence: ``index -> [H, W]`` arrays, or None without a depth prior.
        track_relative: the tracker's relative motions ``T_{k-1 -> k}`` (camera k-1 to camera k, world units).
        track_state: per frame, what the track's motion into it rests on (``TRACKED``, ``ROTATION_ONLY``, or
            ``LOST``: the track's pose is a motion-model guess, which L_FBA leaves out).
        alignment: per-frame prior alignment, seeded from the track's depth scale.
        test: held-out frames.
        scene_depth: the scene's median depth (track units), which sizes each field.
    """

    n_frames: int
    width: int
    height: int
    K: Intrinsics
    read_frame: Callable[[int], np.ndarray]
    prior: Callable[[int], np.ndarray] | None
    confidence: Callable[[int], np.ndarray] | None
    track_relative: np.ndarray
    track_state: np.ndarray
    alignment: DepthAlignment
    test: np.ndarray
    scene_depth: float


class IncrementalFit:
    """Runs the loop over frames ``0..N-1``; the caller supplies frames and persists closed fields.

    ``config`` is the fit's: its ``incremental``, ``train``, ``sampling`` and ``field`` parts and ``seed`` are used.
    """

    def __init__(self, inputs: LoopInputs, config: FitConfig, device: str) -> None:
        n_frames, width, height, K = inputs.n_frames, inputs.width, inputs.height, inputs.K
        self.n, self.width, self.height, self.K = n_frames, width, height, K
        self.read_frame, self.prior, self.confidence = inputs.read_frame, inputs.prior, inputs.confidence
        self.relative, self.track_state = inputs.track_relative, inputs.track_state
        self.alignment, self.test, self.scene_depth = inputs.alignment, inputs.test, inputs.scene_depth
        self.spec, self.train, self.sampling, self.field_spec = (
            config.incremental,
            config.train,
            config.sampling,
            config.field,
        )
        self.device, self.seed = device, config.seed
        self.poses = PoseSet(np.repeat(np.eye(4)[None], n_frames, 0)).to(device)
        self.appearance = FrameAppearance(n_frames).to(device) if self.spec.appearance else None
        self.frozen = np.zeros(n_frames, bool)
        self.posed = np.zeros(n_frames, bool)
        self.view_c2w: dict[int, np.ndarray] = {}  # held-out frames' photometrically fitted view poses
        self.store = FrameStore(width, height, device)
        self.flow = DenseFlow(width, height)
        self._grey: dict[int, np.ndarray] = {}
        self.flows: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self.Kt = torch.as_tensor(K.as_array(), dtype=torch.float32, device=device)
        self.uv = pixel_centres(width, height).astype(np.float32)
        self.peak_window = 0
        self._pose_opt: torch.optim.Optimizer | None = None
        self._life = 1

    # ------------------------------------------------------------------------------------------ frames
    def _hold(self, k: int) -> None:
        if k in self.store:
            return
        rgb = self.read_frame(k)
        self.store.add(
            k,
            rgb,
            None if self.prior is None else self.prior(k),
            None if self.confidence is None else self.confidence(k),
        )
        self._grey[k] = self.flow.prepare(rgb)
        if k - 1 in self.store:
            self._add_flow(k - 1, k)

    def _add_flow(self, a: int, b: int) -> None:
        fwd, bwd = self.flow(self._grey[a], self._grey[b]), self.flow(self._grey[b], self._grey[a])
        for src, dst, f, g in ((a, b, fwd, bwd), (b, a, bwd, fwd)):
            err, inside = forward_backward_error(self.uv, f, g)
            valid = torch.from_numpy((inside & (err < 1.0)).reshape(-1)).to(self.device)
            self.flows[(src, dst)] = (torch.from_numpy(f.reshape(-1, 2)).to(self.device), valid)

    def _release(self, keep: set[int]) -> None:
        for k in self.store.indices:
            if k not in keep:
                self.store.release(k)
                self._grey.pop(k, None)
        for key in [key for key in self.flows if key[0] not in keep or key[1] not in keep]:
            del self.flows[key]

    # ------------------------------------------------------------------------------------------- poses
    def _init_pose(self, k: int) -> None:
        """The last train frame's refined pose composed with the tracker's relative motions since (identity
        for frame 0). Held-out frames are never the anchor: nothing of theirs steers the trajectory."""
        if k == 0:
            self.poses.set(0, np.eye(4))
        else:
            anchor = k - 1
            while anchor > 0 and self.test[anchor]:
                anchor -= 1
            c2w = self.poses.matrices_of([anchor])[0]
            for j in range(anchor + 1, k + 1):
                c2w = c2w @ invert_pose(self.relative[j])
            self.poses.set(k, c2w)
        self.posed[k] = True

    def _pose_optimizer(self) -> torch.optim.Optimizer:
        """Adam over the pose twists and, when learned, the frames' appearance (the last group)."""
        groups = [
            {"params": [self.poses.rho], "lr": self.spec.lr_translation},
            {"params": [self.poses.omega], "lr": self.spec.lr_rotation},
        ]
        if self.appearance is not None:
            groups.append({"params": [self.appearance.delta], "lr": self.spec.lr_appearance})
        return torch.optim.Adam(groups, betas=(0.9, 0.999))

    def _frame_parameters(self) -> list[torch.nn.Parameter]:
        """What is optimised per frame: the pose twists and the appearance."""
        return [self.poses.rho, self.poses.omega] + ([] if self.appearance is None else [self.appearance.delta])

    # ------------------------------------------------------------------------------------------- losses
    def _joint_loss(
        self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor], losses: dict[str, float], window: list[int]
    ) -> torch.Tensor:
        spec = self.spec
        total = out["depth"].sum() * 0.0
        scale = float(max(self.width, self.height))
        if spec.flow_weight > 0:
            sub = torch.arange(min(spec.flow_pixels, len(batch["index"])), device=self.device)
            index, uv, pixel, depth = batch["index"][sub], batch["uv"][sub], batch["pixel"][sub], out["depth"][sub]
            for name, offset in (("flow_fwd", 1), ("flow_bwd", -1)):
                rows, flows, valids, targets = [], [], [], []
                for k in torch.unique(index).tolist():
                    if (k, k + offset) not in self.flows:
                        continue
                    f, v = self.flows[(k, k + offset)]
                    sel = torch.nonzero(index == k)[:, 0]
                    rows.append(sel)
                    flows.append(f[pixel[sel]])
                    valids.append(v[pixel[sel]])
                    targets.append(torch.full_like(sel, k + offset))
                if not rows:
                    continue
                rows_t, target_t = torch.cat(rows), torch.cat(targets)
                a_to_b = torch.linalg.inv(self.poses(target_t)) @ self.poses(index[rows_t])
                term = induced_flow_loss(
                    self.Kt, uv[rows_t], depth[rows_t], a_to_b, torch.cat(flows), torch.cat(valids), scale
                )
                total = total + spec.flow_weight * term
                losses[name] = float(term.detach())
        if self.appearance is not None and spec.appearance_weight > 0:
            total = total + spec.appearance_weight * self.appearance.regulariser(batch["index"])
        if spec.fba_weight > 0 and self.prior is not None:
            pairs = [k for k in window if k - 1 in window and not self.frozen[k]]
            if pairs:
                total = total + spec.fba_weight * self._fba_term(pairs, losses)
        return total

    def _fba_term(self, pairs: list[int], losses: dict[str, float]) -> torch.Tensor:
        """Reprojection consistency of each open pair ``(k-1, k)`` with the tracker's relative pose; a pair with a
        frame the track lost has no measured motion (the track's pose there is a motion-model guess)."""
        pairs = [k for k in pairs if self.track_state[k] != LOST and self.track_state[k - 1] != LOST]
        if not pairs:
            return torch.zeros((), device=self.device)
        gen = torch.Generator().manual_seed(len(pairs))
        pix = torch.randint(0, self.width * self.height, (self.spec.fba_points,), generator=gen).to(self.device)
        uv = torch.stack([pix % self.width, pix // self.width], -1).float() + 0.5
        depth = torch.full((len(pairs), len(pix)), self.scene_depth, device=self.device)
        with_prior = [row for row, k in enumerate(pairs) if k - 1 in self.store.prior]
        if with_prior:
            previous = [pairs[row] - 1 for row in with_prior]
            prior = torch.stack([self.store.prior[k][pix] for k in previous])
            frames = torch.tensor(previous, device=self.device).repeat_interleave(len(pix))
            inv = self.alignment.aligned_inverse(frames, prior.reshape(-1))
            inv = inv.reshape(prior.shape)
            depth[with_prior] = torch.where(inv > 0, 1 / inv.clamp_min(1e-9), depth[with_prior])
        points = backproject(uv.expand(len(pairs), -1, -1), depth, self.Kt)
        index = torch.tensor(pairs, device=self.device)
        refined = torch.linalg.inv(self.poses(index)) @ self.poses(index - 1)
        tracked = torch.as_tensor(self.relative[pairs], dtype=torch.float32, device=self.device)
        rotation_only = torch.from_numpy(self.track_state[pairs] == ROTATION_ONLY).to(self.device)
        term = fba_consistency_loss(self.Kt, points, refined, tracked, rotation_only)
        losses["fba"] = float(term.detach())
        return term

    # --------------------------------------------------------------------------------------------- loop
    def _new_field(self, index: int, centre_frame: int) -> FieldTrainer:
        torch.manual_seed(self.seed * 1000 + index)
        rng = np.random.default_rng(self.seed * 1000 + index)
        centre = self.poses.matrices_of([centre_frame])[0][:3, 3]
        radius = self.spec.radius_scale * self.scene_depth
        generator = torch.Generator().manual_seed(self.seed * 1000 + index)
        field = VMField(self.field_spec, min(self.train.start_res, self.train.final_res), centre, radius, generator).to(
            self.device
        )
        life = self.spec.init_iters + self.spec.iters_per_frame * self.spec.max_window + self.spec.refine_iters
        train = FieldTrainingConfig(**{**self.train.__dict__, "iters": life})
        return FieldTrainer(
            field,
            self.poses,
            self.K.as_array(),
            self.store,
            self.alignment,
            train,
            self.sampling,
            rng,
            appearance=self.appearance,
        )

    def _steps(self, trainer: FieldTrainer, window: list[int], count: int, recent: list[int]) -> None:
        """``count`` joint steps: the field, and the open poses of the window (not frozen, not held out)."""
        train_frames = [k for k in window if not self.test[k]]
        if not train_frames:  # a window of held-out frames only has nothing to learn from
            return
        # Without pose refinement the rays need no gradient at all, which spares the step its pose backward.
        for p in (self.poses.rho, self.poses.omega):
            p.requires_grad_(self.spec.refine_poses)
        fixed = torch.from_numpy(self.frozen | self.test).to(self.device)
        pose_opt = self._pose_opt
        # The losses reach the window's frames and their flow neighbours on either side.
        span = (min(window) - 1, max(window) + 2)
        for _ in range(count):
            scale = self.spec.pose_lr_decay ** min(trainer.step_count / max(self._life, 1), 1.0)
            pose_opt.param_groups[0]["lr"] = self.spec.lr_translation * scale
            pose_opt.param_groups[1]["lr"] = self.spec.lr_rotation * scale
            pose_opt.zero_grad(set_to_none=True)
            with self.poses.evaluated_once(*span):
                trainer.step(
                    train_frames,
                    extra_loss=lambda batch, outputs, loss: self._joint_loss(batch, outputs, loss, window),
                    recent=[k for k in recent if not self.test[k]],
                )
            for p in self._frame_parameters():
                if p.grad is not None:
                    p.grad[fixed] = 0
            pose_opt.step()
            if trainer.step_count % TRIM_EVERY == 0:
                trim_memory()

    def _bound_reached(self, trainer: FieldTrainer, window: list[int], newest: int) -> bool:
        if self.spec.single_field:
            return False
        position = self.poses.matrices_of([newest])[0][:3, 3]
        drift = float(np.abs(position - trainer.field.centre.cpu().numpy()).max()) / trainer.field.radius
        return drift > self.spec.max_drift or len(window) >= self.spec.max_window

    def view_poses(self) -> np.ndarray:
        """The pose each frame is rendered from: a held-out frame's fitted view pose, else its trajectory pose."""
        c2w = self.poses.matrices()
        for k, pose in self.view_c2w.items():
            c2w[k] = pose
        return c2w

    def _optimise_test_poses(self, trainer: FieldTrainer, frames: list[int]) -> None:
        """Held-out view poses (and appearance) against the frozen field, photometric loss only (field untouched).

        The photometric optimum of a held-out pose is where its render matches best, which is not its best
        estimate: on a 40-frame corridor it turned the held-out frames' relative rotations 0.36 degrees RMS off
        where the chain's were 0.03 off (docs/fit.md). So the optimised pose is kept as the frame's view pose,
        and its trajectory pose is the chain's from the final train poses."""
        tests = [k for k in frames if self.test[k] and not self.frozen[k]]
        for k in tests:
            self._init_pose(k)
        if not tests or self.spec.test_pose_iters <= 0:
            return
        chain = self.poses.matrices_of(tests)
        optimizer = self._pose_optimizer()
        for p in trainer.field.parameters():
            p.requires_grad_(False)
        for p in self._frame_parameters():
            p.requires_grad_(True)
        others = torch.ones(self.n, dtype=torch.bool, device=self.device)
        others[tests] = False
        for _ in range(self.spec.test_pose_iters):
            optimizer.zero_grad(set_to_none=True)
            batch = trainer.sample_batch(tests, tests)
            out = trainer.render_batch(batch)
            loss = photometric_loss(trainer.seen_colours(out, batch), batch["rgb"])
            if self.appearance is not None:
                loss = loss + self.spec.appearance_weight * self.appearance.regulariser(batch["index"])
            loss.backward()
            for p in self._frame_parameters():
                p.grad[others] = 0
            optimizer.step()
        for k, fitted, pose in zip(tests, self.poses.matrices_of(tests), chain):
            self.view_c2w[k] = fitted
            self.poses.set(k, pose)
        trim_memory()

    def _bake(self) -> None:
        """Fold every twist into its base pose, so that what is saved is exactly what continues.

        The artifact stores the poses re-orthonormalised in float64, and a resumed run takes them back as
        float32 bases; that round trip can move a base by one float32 step, which later fields amplify. So the
        bases are taken through it until it leaves them unchanged (at most 4 rounds)."""
        posed = np.nonzero(self.posed)[0]
        for _ in range(4):
            before = self.poses.base[posed].clone()
            c2w = self.poses.matrices()
            for k in posed:
                self.poses.set(int(k), c2w[k])
            if torch.equal(self.poses.base[posed], before):
                break

    @torch.no_grad()
    def refined_depth(self, trainer: FieldTrainer, frames: list[int]) -> dict[int, np.ndarray]:
        """Rendered z-depth of ``frames`` from the field (the jointly refined depth)."""
        out = {}
        for k in frames:
            c2w = self.poses(torch.tensor([k], device=self.device))[0]
            depth = render_image(trainer.field, self.Kt, c2w, self.width, self.height, self.sampling, colour=False)
            out[k] = depth["depth"].cpu().numpy()
        return out

    def _close(
        self, trainer: FieldTrainer, field_index: int, window: list[int], field_frames: list[int], last: bool, on_close
    ) -> list[int]:
        """Refine the window, freeze the field and its poses, report it; return the next window."""
        self._steps(trainer, window, self.spec.refine_iters, window[-2:])
        self._optimise_test_poses(trainer, field_frames)
        self.frozen[field_frames] = True
        self._bake()
        self.alignment.forget()
        next_window = [] if last else window[-self.spec.overlap :]
        names = ("step", "total", "photometric", "depth", "psnr")
        closed = ClosedField(
            field_index,
            trainer.field,
            list(field_frames),
            list(next_window),
            {n: list(getattr(trainer.log, n)) for n in names},
        )
        if on_close is not None:
            on_close(closed, self, trainer)
        self._release(set(next_window))
        trim_memory()
        return next_window

    def _open(self, field_index: int, window: list[int], centre_frame: int) -> FieldTrainer:
        for k in window:
            self._hold(k)
        trainer = self._new_field(field_index, centre_frame)
        self._pose_opt = self._pose_optimizer()
        self._life = trainer.spec.iters
        self._steps(trainer, window, self.spec.init_iters, window[-2:])
        return trainer

    def run(self, start_field: int = 0, start_window: list[int] | None = None, on_close=None) -> None:
        """Run from field ``start_field``, whose window ``start_window`` is posed and frozen (a resumed
        run), or from the start; ``on_close(closed, loop, trainer)`` is called as each field freezes."""
        field_index = start_field
        if start_window is None:
            window = list(range(min(self.spec.init_frames, self.n)))
            for k in window:
                self._init_pose(k)
            self.frozen[0] = True  # the first camera fixes the gauge
            trainer = self._open(field_index, window, window[0])
        else:
            window = list(start_window)
            trainer = self._open(field_index, window, window[-1])
        field_frames = list(window)
        for k in progress.track(range(window[-1] + 1, self.n), "fit frames"):
            if self._bound_reached(trainer, window, window[-1]):
                window = self._close(trainer, field_index, window, field_frames, False, on_close)
                field_index += 1
                trainer = self._open(field_index, window, window[-1])
                field_frames = list(window)
            self._init_pose(k)
            self._hold(k)
            window.append(k)
            field_frames.append(k)
            self.peak_window = max(self.peak_window, len(window))
            self._steps(trainer, window, self.spec.iters_per_frame, [k, k - 1])
        self._close(trainer, field_index, window, field_frames, True, on_close)
