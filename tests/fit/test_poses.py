"""The fit's pose set: one evaluation per optimiser step against one per call."""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from stages.fit.trainer import PoseSet


def test_poses_evaluated_once_per_step_match_per_call_poses_and_gradients():
    rng = np.random.default_rng(0)
    c2w = np.repeat(np.eye(4)[None], 6, 0)
    c2w[:, :3, 3] = rng.normal(size=(6, 3))

    def losses(shared: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
        poses = PoseSet(c2w)
        with torch.no_grad():
            poses.rho.copy_(torch.from_numpy(rng_twists[:, :3]))
            poses.omega.copy_(torch.from_numpy(rng_twists[:, 3:]))
        uses = [torch.tensor([1, 2, 2, 3]), torch.tensor([4, 1]), torch.tensor([0, 5])]  # 0 and 5 outside the span
        with poses.evaluated_once(1, 5) if shared else contextlib.nullcontext():
            matrices = [poses(index) for index in uses]
        loss = sum((m * torch.arange(16.0).reshape(4, 4)).sum() * (i + 1) for i, m in enumerate(matrices))
        loss.backward()
        return torch.cat(matrices), [poses.rho.grad, poses.omega.grad]

    rng_twists = rng.normal(scale=0.1, size=(6, 6)).astype(np.float32)
    per_call, per_call_grads = losses(False)
    shared, shared_grads = losses(True)
    torch.testing.assert_close(shared, per_call, rtol=0, atol=1e-6)
    for a, b in zip(shared_grads, per_call_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
