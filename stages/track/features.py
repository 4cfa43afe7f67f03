"""Multi-level features for feature-metric alignment: a small UNet (learned) and an image pyramid (weight-free).

Both return, for an ``[B, 3, H, W]`` image in [0, 1], a list of levels from coarse to fine, each a pair
``(features [B, D, h, w], confidence [B, 1, h, w])`` with its stride. Features are L2-normalised per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..common.errors import DpsrInputError

STRIDES = (16, 4, 1)  # coarse to fine
DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "fba_unet.pt"


@dataclass
class Level:
    features: torch.Tensor  # [B, D, h, w], unit norm per pixel
    confidence: torch.Tensor  # [B, 1, h, w] in (0, 1)
    stride: int


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1),
        nn.ReLU(inplace=True),
    )


class UNetFeatures(nn.Module):
    """A UNet encoder-decoder with heads at strides 16, 4 and 1: ``dims`` feature channels plus one confidence
    channel (sigmoid) per level. About 0.5 M parameters (2 MB in float32)."""

    def __init__(self, dims: tuple[int, int, int] = (32, 32, 16), width: int = 16):
        super().__init__()
        w = width
        self.enc = nn.ModuleList(
            [_block(3, w), _block(w, 2 * w), _block(2 * w, 4 * w), _block(4 * w, 4 * w), _block(4 * w, 8 * w)]
        )
        # Decoder from stride 16 up to stride 1, with skip connections.
        self.dec16 = _block(8 * w, 4 * w)
        self.dec4 = _block(4 * w + 4 * w, 2 * w)  # up from 16 to 4 (via 8), plus the stride-4 skip
        self.up8 = _block(4 * w + 4 * w, 4 * w)
        self.dec2 = _block(2 * w + 2 * w, w)
        self.dec1 = _block(w + w, w)
        self.heads = nn.ModuleList(
            [nn.Conv2d(4 * w, dims[0] + 1, 1), nn.Conv2d(2 * w, dims[1] + 1, 1), nn.Conv2d(w, dims[2] + 1, 1)]
        )

    def forward(self, image: torch.Tensor) -> list[Level]:
        x = image - 0.5
        skips = []
        for k, block in enumerate(self.enc):
            x = block(x if k == 0 else F.max_pool2d(x, 2))
            skips.append(x)  # strides 1, 2, 4, 8, 16
        s1, s2, s4, s8, s16 = skips
        d16 = self.dec16(s16)
        d8 = self.up8(torch.cat([_up(d16, s8), s8], 1))
        d4 = self.dec4(torch.cat([_up(d8, s4), s4], 1))
        d2 = self.dec2(torch.cat([_up(d4, s2), s2], 1))
        d1 = self.dec1(torch.cat([_up(d2, s1), s1], 1))
        levels = []
        for feat, head, stride in zip((d16, d4, d1), self.heads, STRIDES):
            out = head(feat)
            levels.append(Level(F.normalize(out[:, :-1], dim=1), torch.sigmoid(out[:, -1:]), stride))
        return levels


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class ImagePyramid(nn.Module):
    """Classical direct alignment: Gaussian-pyramid levels of normalised intensity and its gradients."""

    def forward(self, image: torch.Tensor) -> list[Level]:
        gray = 0.299 * image[:, 0:1] + 0.587 * image[:, 1:2] + 0.114 * image[:, 2:3]
        gray = (gray - gray.mean(dim=(2, 3), keepdim=True)) / (gray.std(dim=(2, 3), keepdim=True) + 1e-6)
        levels = []
        g, current = gray, 1
        by_stride = {}
        for stride in sorted(STRIDES):
            g = _gaussian_down(g, stride // current)
            current = stride
            by_stride[stride] = g
        for stride in STRIDES:
            g = by_stride[stride]
            gx = (
                F.pad(g, (0, 2, 0, 0), mode="replicate")[..., 2:] - F.pad(g, (2, 0, 0, 0), mode="replicate")[..., :-2]
            ) / 2
            gy = (
                F.pad(g, (0, 0, 0, 2), mode="replicate")[..., 2:, :]
                - F.pad(g, (0, 0, 2, 0), mode="replicate")[..., :-2, :]
            ) / 2
            feats = torch.cat([g, gx, gy], 1)
            levels.append(Level(feats, torch.ones_like(g), stride))
        return levels


_BINOMIAL = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def _gaussian_down(x: torch.Tensor, stride: int) -> torch.Tensor:
    """Blur with a 5-tap binomial and halve, ``log2(stride)`` times (a Gaussian pyramid)."""
    k = _BINOMIAL.to(x.dtype).to(x.device)
    while stride > 1:
        x = F.pad(x, (2, 2, 2, 2), mode="replicate")
        x = F.conv2d(F.conv2d(x, k.view(1, 1, 1, -1)), k.view(1, 1, -1, 1))[..., ::2, ::2]
        stride //= 2
    return x


def load_unet(path: Path | None = None) -> UNetFeatures:
    """The UNet with the shipped weights (or those at ``path``)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise DpsrInputError(f"FBA feature weights {path} do not exist (train them with dpsr train-fba)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DpsrInputError(f"cannot read FBA feature weights {path}: {type(exc).__name__}") from None
    model = UNetFeatures(**state.get("config", {})) if isinstance(state, dict) and "model" in state else None
    if model is None:
        raise DpsrInputError(f"{path} is not a dpsr FBA weights file (no 'model' entry)")
    try:
        model.load_state_dict(state["model"], strict=True)
    except RuntimeError as exc:
        raise DpsrInputError(f"{path} does not fit the FBA UNet: {str(exc).splitlines()[0]}") from None
    return model.eval()
