"""The field trainer's depth loss on the prior's unconfident pixels."""

from __future__ import annotations

import numpy as np
import torch

from stages.common.radiance.volume import SamplingConfig, render_image
from stages.fit.trainer import DepthAlignment, FieldTrainer, FieldTrainingConfig, FrameStore, PoseSet
from tests.fit.test_appearance import H, K, W, tiny_field


def test_the_prior_s_filled_pixels_shape_an_untextured_wall():
    """Photometry cannot place a uniform wall; the prior's hole-filled depth (confidence below
    ``prior_confidence``) must still reach L_d, or the field leaves the wall at any depth (here: empty)."""
    torch.manual_seed(0)
    grey = np.full((H, W, 3), 128, np.uint8)
    depth = np.broadcast_to(np.linspace(0.8, 1.6, W)[None], (H, W))  # a wall turned away to the right
    store = FrameStore(W, H)
    store.add(0, grey, 1 / depth, np.full((H, W), 0.05))  # every pixel filled, none measured
    poses = PoseSet(np.eye(4)[None]).freeze()
    field = tiny_field()
    spec = FieldTrainingConfig(
        rays=W * H, frames_per_batch=1, iters=300, final_res=16, upsample_at=(), occupancy_at=(), tv_weight=0
    )
    sampling = SamplingConfig(strat=16, surface=0, bf16=False)
    alignment = DepthAlignment(1, shift=False)
    trainer = FieldTrainer(field, poses, K, store, alignment, spec, sampling, np.random.default_rng(0))
    for _ in range(spec.iters):
        trainer.step([0])
    with torch.no_grad():
        out = render_image(field, torch.as_tensor(K, dtype=torch.float32), poses(torch.tensor([0]))[0], W, H, sampling)
    assert float(out["acc"].min()) > 0.9
    rendered = out["depth"].numpy()
    # L_d sees depth up to scale: the wall's shape (its far edge over its near edge) is what it can fix.
    ratio = rendered[:, -3:].mean() / rendered[:, :3].mean()
    assert abs(ratio / (depth[:, -3:].mean() / depth[:, :3].mean()) - 1) < 0.1, ratio
