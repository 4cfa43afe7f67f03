"""Per-frame appearance: recovery of a known exposure change, and held-out transforms fitted against a frozen field."""

from __future__ import annotations

import numpy as np
import torch

from stages.common.radiance.appearance import IDENTITY, FrameAppearance, apply_affine
from stages.common.radiance.field import FieldConfig, VMField
from stages.common.radiance.volume import SamplingConfig
from stages.fit.trainer import DepthAlignment, FieldTrainer, FieldTrainingConfig, FrameStore, PoseSet

W, H = 16, 12
K = np.array([14.0, 14.0, 8.0, 6.0])
GAIN, BIAS = np.array([0.7, 1.25, 0.8]), np.array([0.08, -0.05, 0.04])


def _image() -> np.ndarray:
    """Smooth colours whose three channels vary independently (red along u, green along v, blue neither)."""
    u, v = np.meshgrid((np.arange(W) + 0.5) / W, (np.arange(H) + 0.5) / H)
    rgb = np.stack([u, v, 0.5 + 0.5 * np.cos(np.pi * u) * np.cos(np.pi * v)], -1) * 0.6 + 0.15
    return np.round(rgb * 255).astype(np.uint8)


def tiny_field() -> VMField:
    """A small field centred one unit in front of an identity camera."""
    return VMField(
        FieldConfig(density_rank=2, app_rank=4, app_dim=8, hidden=16),
        16,
        np.array([0.0, 0.0, 1.0]),
        1.0,
        torch.Generator().manual_seed(0),
    )


def _trainer(images: list[np.ndarray], appearance: FrameAppearance) -> FieldTrainer:
    store = FrameStore(W, H)
    for k, image in enumerate(images):
        store.add(k, image, None, None)
    poses = PoseSet(np.repeat(np.eye(4)[None], len(images), 0)).freeze()  # one camera: only the colours differ
    field = tiny_field()
    spec = FieldTrainingConfig(
        rays=2 * W * H, frames_per_batch=2, iters=400, final_res=16, upsample_at=(), occupancy_at=(), tv_weight=0
    )
    sampling = SamplingConfig(strat=8, surface=0, bf16=False)
    alignment = DepthAlignment(len(images), shift=False)
    rng = np.random.default_rng(0)
    return FieldTrainer(field, poses, K, store, alignment, spec, sampling, rng, appearance=appearance)


def test_a_known_gain_and_bias_are_recovered():
    torch.manual_seed(0)
    image = _image()
    seen = np.round(np.clip(image / 255 * GAIN + BIAS, 0, 1) * 255).astype(np.uint8)
    appearance = FrameAppearance(2)
    trainer = _trainer([image, seen], appearance)
    optimizer = torch.optim.Adam([appearance.delta], lr=1e-2)
    for _ in range(200):  # the field learns frame 0 first, as a new frame joins a field that knows the scene
        trainer.step([0])
    for _ in range(150):
        optimizer.zero_grad(set_to_none=True)
        trainer.step([0, 1])
        appearance.delta.grad[0] = 0  # frame 0 keeps the identity: the field holds its colours
        optimizer.step()
    affine = appearance.affine()
    assert np.array_equal(affine[0], IDENTITY)
    assert np.abs(np.diag(affine[1, :, :3]) - GAIN).max() < 0.05, affine[1]
    assert np.abs(affine[1, :, 3] - BIAS).max() < 0.03, affine[1]
    assert np.abs(affine[1, :, :3] - np.diag(np.diag(affine[1, :, :3]))).max() < 0.05  # no invented colour mixing


def test_apply_affine_is_the_transform_the_fit_learns():
    appearance = FrameAppearance(3)
    affine = np.concatenate([np.diag(GAIN), BIAS[:, None]], 1)
    appearance.load(np.stack([IDENTITY, affine, affine]))
    rgb = torch.rand(5, 3)
    fitted = appearance(rgb, torch.tensor([1, 1, 2, 2, 1])).detach().numpy()
    assert np.allclose(fitted, apply_affine(rgb.numpy(), affine), atol=1e-6)
    assert np.allclose(appearance(rgb, torch.zeros(5, dtype=torch.long)).detach().numpy(), rgb.numpy())


def test_held_out_appearance_is_fitted_against_the_frozen_field_alone():
    from stages.common.geometry import Intrinsics
    from stages.fit.incremental import IncrementalConfig, IncrementalFit, LoopInputs
    from stages.fit.run import FitConfig

    n = 8
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (n, H, W, 3), dtype=np.uint8)
    relative = np.repeat(np.eye(4)[None], n, 0)
    relative[1:, 2, 3] = -0.05
    test = np.zeros(n, bool)
    test[[3, 6]] = True
    inputs = LoopInputs(
        n_frames=n,
        width=W,
        height=H,
        K=Intrinsics(*K),
        read_frame=images.__getitem__,
        prior=None,
        confidence=None,
        track_relative=relative,
        track_state=np.zeros(n, np.uint8),
        alignment=DepthAlignment(n, shift=False),
        test=test,
        scene_depth=1.0,
    )
    config = FitConfig(
        incremental=IncrementalConfig(
            init_frames=3,
            init_iters=2,
            iters_per_frame=2,
            refine_iters=2,
            max_window=5,
            overlap=2,
            test_pose_iters=5,
            appearance=True,
        ),
        train=FieldTrainingConfig(rays=64, frames_per_batch=2, final_res=8, upsample_at=(), occupancy_at=()),
        sampling=SamplingConfig(strat=8, surface=0, bf16=False),
        field=FieldConfig(density_rank=2, app_rank=2, hidden=8),
    )
    loop = IncrementalFit(inputs, config, "cpu")
    optimise, calls = loop._optimise_test_poses, []

    def watched(trainer, frames):
        field_before = {k: v.clone() for k, v in trainer.field.state_dict().items()}
        before = loop.appearance.delta.detach().clone()
        open_held_out = [k for k in frames if test[k] and not loop.frozen[k]]  # an earlier field fitted the rest
        optimise(trainer, frames)
        field_after = trainer.field.state_dict()
        unchanged = all(torch.equal(field_before[k], field_after[k]) for k in field_before)
        calls.append((open_held_out, unchanged, before, loop.appearance.delta.detach().clone()))

    loop._optimise_test_poses = watched
    loop.run()
    assert calls
    assert sorted(k for held_out, *_ in calls for k in held_out) == [3, 6]
    for held_out, field_unchanged, before, after in calls:
        assert field_unchanged
        moved = (after - before).abs().amax((1, 2)) > 0
        assert moved[held_out].all() and moved.sum() == len(held_out)
    # Train frames learned theirs with the field; frame 0 keeps the identity (the gauge).
    affine = loop.appearance.affine()
    assert np.abs(affine[[1, 2, 4]] - affine[0]).max() > 0
    assert np.array_equal(affine[0], IDENTITY)
