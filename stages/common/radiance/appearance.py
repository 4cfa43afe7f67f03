"""Per-frame appearance: an affine colour transform per frame, for the exposure and white balance a camera changes.

A frame's colours are ``c' = A c + b`` of what the field renders. It is learned as ``c' = c + D[:, :3] (c - 1/2)
+ D[:, 3]``, pulled towards ``D = 0``: centred on mid-grey, a change of gain does not also shift every colour,
so the gain and the offset do not trade against each other while they are learned. The field holds the scene's
colours as frame 0 saw them (frame 0 keeps the identity, which fixes the gauge); fit learns the transforms of
its train frames with the field and those of held-out frames with their poses, and render applies a fit frame's
own.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

IDENTITY = np.concatenate([np.eye(3), np.zeros((3, 1))], 1)  # [A | b] of a frame that saw the field's colours


class FrameAppearance(nn.Module):
    """Affine colour transforms of ``n_frames`` frames, identity at the start."""

    def __init__(self, n_frames: int) -> None:
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(n_frames, 3, 4))

    def forward(self, rgb: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Colours ``[B, 3]`` of rays from frames ``index [B]``, as those frames saw them."""
        d = self.delta[index]
        return rgb + (d[:, :, :3] @ (rgb - 0.5)[..., None])[..., 0] + d[:, :, 3]

    def regulariser(self, index: torch.Tensor) -> torch.Tensor:
        """Mean squared distance from the identity of the transforms of ``index``."""
        return self.delta[index].square().mean()

    def affine(self) -> np.ndarray:
        """``[N, 3, 4]``: ``[A | b]`` per frame, with ``c' = A c + b``."""
        d = self.delta.detach().cpu().double().numpy()
        gain = np.eye(3) + d[:, :, :3]
        offset = d[:, :, 3] - 0.5 * d[:, :, :3].sum(-1)
        return np.concatenate([gain, offset[..., None]], -1)

    def load(self, affine: np.ndarray) -> None:
        """Set every frame's transform from :meth:`affine`'s layout."""
        affine = np.asarray(affine, np.float64)
        d_gain = affine[:, :, :3] - np.eye(3)
        d_offset = affine[:, :, 3] + 0.5 * d_gain.sum(-1)
        with torch.no_grad():
            self.delta.copy_(torch.as_tensor(np.concatenate([d_gain, d_offset[..., None]], -1), dtype=torch.float32))


def apply_affine(rgb: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """An image ``[H, W, 3]`` through one frame's ``[A | b]`` (``[3, 4]``)."""
    return rgb @ affine[:, :3].T.astype(rgb.dtype) + affine[:, 3].astype(rgb.dtype)
