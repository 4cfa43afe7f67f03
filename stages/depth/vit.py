"""Dense-prediction transformers in plain torch, with the official checkpoints' parameter names.

Two families, one decoder:

* ``dpt-hybrid`` (MiDaS v3 ``dpt_hybrid-midas-501f0c75.pt``): a ResNet-50 stem with group norm and weight
  standardisation cuts the image into 16x16 patches (the "hybrid" embedding), 12 pre-norm ViT-Base blocks
  follow (z' = z + MSA(LN(z)), z = z' + MLP(LN(z'))), and reassemble + fusion stages feed a head that ends in a
  ReLU, so inverse depth is non-negative; the head upsamples bilinearly to the input size.
* ``da2-vits`` / ``da2-vitb`` / ``da2-vitl`` (Depth Anything V2): a DINOv2 encoder (14x14 patches, LayerScale)
  with the same DPT-style reassemble/fusion decoder.

Module attribute names mirror the original code (``pretrained.model...``, ``scratch.refinenet1...`` for MiDaS;
``pretrained...``, ``depth_head...`` for Depth Anything V2), so official state dicts load with ``strict=True``.
:data:`SPECS` is the one place that holds the sizes of every model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..common.errors import DpsrInputError


@dataclass(frozen=True)
class VitSpec:
    """Sizes of one model of the family.

    Attributes:
        family: ``midas-hybrid`` or ``depth-anything-v2``.
        embed_dim, depth, heads: the transformer.
        patch: patch size in pixels.
        grid: side of the position-embedding grid the checkpoint was trained with.
        hooks: blocks whose outputs feed the decoder (the hybrid uses two ResNet stages instead of the first two).
        reassemble: channels of the four reassembled feature maps.
        features: channels of the fusion stages.
        resnet_layers: blocks per ResNet stage (hybrid only).
        input_size: the model's own inference size (MiDaS resizes to it, keeping the aspect ratio).
        mean, std: input normalisation.
        weights_file: the official checkpoint's file name.
    """

    family: str
    embed_dim: int
    depth: int
    heads: int
    patch: int
    grid: int
    hooks: tuple[int, ...]
    reassemble: tuple[int, int, int, int]
    features: int
    resnet_layers: tuple[int, ...] = ()
    input_size: int = 384
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    weights_file: str = ""

    @property
    def multiple(self) -> int:
        """Input sides must be multiples of this (MiDaS: 32, for its stride-32 level; DINOv2: the patch)."""
        return 32 if self.family == "midas-hybrid" else self.patch


_IMAGENET = dict(mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))
SPECS: dict[str, VitSpec] = {
    "dpt-hybrid": VitSpec(
        "midas-hybrid",
        768,
        12,
        12,
        16,
        24,
        (0, 1, 8, 11),
        (256, 512, 768, 768),
        256,
        resnet_layers=(3, 4, 9),
        input_size=384,
        weights_file="dpt_hybrid-midas-501f0c75.pt",
    ),
    "da2-vits": VitSpec(
        "depth-anything-v2",
        384,
        12,
        6,
        14,
        37,
        (2, 5, 8, 11),
        (48, 96, 192, 384),
        64,
        input_size=518,
        weights_file="depth_anything_v2_vits.pth",
        **_IMAGENET,
    ),
    "da2-vitb": VitSpec(
        "depth-anything-v2",
        768,
        12,
        12,
        14,
        37,
        (2, 5, 8, 11),
        (96, 192, 384, 768),
        128,
        input_size=518,
        weights_file="depth_anything_v2_vitb.pth",
        **_IMAGENET,
    ),
    "da2-vitl": VitSpec(
        "depth-anything-v2",
        1024,
        24,
        16,
        14,
        37,
        (4, 11, 17, 23),
        (256, 512, 1024, 1024),
        256,
        input_size=518,
        weights_file="depth_anything_v2_vitl.pth",
        **_IMAGENET,
    ),
}


# ----------------------------------------------------------------------------------------- transformer
class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block: z' = z + MSA(LN(z)); z = z' + MLP(LN(z')) (with LayerScale for DINOv2)."""

    def __init__(self, dim: int, heads: int, layer_scale: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, dim * 4)
        if layer_scale:
            self.ls1, self.ls2 = LayerScale(dim), LayerScale(dim)
        else:
            self.ls1 = self.ls2 = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


# ------------------------------------------------------------------------------------ hybrid ResNet stem
def _same_pad(x: torch.Tensor, kernel: int, stride: int, value: float = 0.0) -> torch.Tensor:
    """TensorFlow-style SAME padding (more on the bottom/right), as timm's ``*Same`` layers do."""
    ih, iw = x.shape[-2:]
    ph = max((math.ceil(ih / stride) - 1) * stride + kernel - ih, 0)
    pw = max((math.ceil(iw / stride) - 1) * stride + kernel - iw, 0)
    if ph or pw:
        x = F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2), value=value)
    return x


class StdConv2dSame(nn.Conv2d):
    """Convolution with weight standardisation (per output channel) and SAME padding, no bias."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, eps: float = 1e-8):
        super().__init__(cin, cout, kernel, stride=stride, padding=0, bias=False)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight
        var, mean = torch.var_mean(w, dim=(1, 2, 3), keepdim=True, unbiased=False)
        w = (w - mean) / torch.sqrt(var + self.eps)
        return F.conv2d(_same_pad(x, self.kernel_size[0], self.stride[0]), w, None, self.stride)


class GroupNormAct(nn.GroupNorm):
    def __init__(self, channels: int, act: bool = True):
        super().__init__(32, channels, eps=1e-5)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = super().forward(x)
        return F.relu(x) if self.act else x


class Downsample(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv = StdConv2dSame(cin, cout, 1, stride)
        self.norm = GroupNormAct(cout, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(x))


class Bottleneck(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, downsample: bool):
        super().__init__()
        mid = cout // 4
        self.downsample = Downsample(cin, cout, stride) if downsample else None
        self.conv1, self.norm1 = StdConv2dSame(cin, mid, 1), GroupNormAct(mid)
        self.conv2, self.norm2 = StdConv2dSame(mid, mid, 3, stride), GroupNormAct(mid)
        self.conv3, self.norm3 = StdConv2dSame(mid, cout, 1), GroupNormAct(cout, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.downsample(x) if self.downsample is not None else x
        x = self.norm1(self.conv1(x))
        x = self.norm2(self.conv2(x))
        x = self.norm3(self.conv3(x))
        return F.relu(x + shortcut)


class ResNetStage(nn.Module):
    def __init__(self, cin: int, cout: int, n_blocks: int, stride: int):
        super().__init__()
        self.blocks = nn.Sequential(
            *(Bottleneck(cin if i == 0 else cout, cout, stride if i == 0 else 1, i == 0) for i in range(n_blocks))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(x)


class ResNetStem(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = StdConv2dSame(3, 64, 7, 2)
        self.norm = GroupNormAct(64)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.conv(x))
        return F.max_pool2d(_same_pad(x, 3, 2, value=float("-inf")), 3, 2)


class ResNetBackbone(nn.Module):
    """ResNet-50 (v2 layout, not pre-activation) up to stride 16, as in ViT-Hybrid."""

    def __init__(self, layers: tuple[int, ...]):
        super().__init__()
        self.stem = ResNetStem()
        widths = [256 * 2**i for i in range(len(layers))]
        self.stages = nn.ModuleList(
            ResNetStage(64 if i == 0 else widths[i - 1], widths[i], n, 1 if i == 0 else 2) for i, n in enumerate(layers)
        )


class HybridEmbed(nn.Module):
    def __init__(self, layers: tuple[int, ...], dim: int):
        super().__init__()
        self.backbone = ResNetBackbone(layers)
        self.proj = nn.Conv2d(256 * 2 ** (len(layers) - 1), dim, 1)


class HybridViT(nn.Module):
    """timm's ``vit_base_resnet50_384`` under the names MiDaS saved it with (``pretrained.model``)."""

    def __init__(self, spec: VitSpec):
        super().__init__()
        d = spec.embed_dim
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, spec.grid**2 + 1, d))
        self.patch_embed = HybridEmbed(spec.resnet_layers, d)
        self.blocks = nn.ModuleList(Block(d, spec.heads, layer_scale=False) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self.head = nn.Linear(d, 1000)  # ImageNet classifier: in the checkpoint, unused for depth


class ProjectReadout(nn.Module):
    """Concatenate the class token to every patch token and project back (DPT's "project" readout)."""

    def __init__(self, dim: int):
        super().__init__()
        self.project = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        patches = x[:, 1:]
        return self.project(torch.cat([patches, x[:, :1].expand_as(patches)], -1))


class _Reassemble(nn.Module):
    """MiDaS's ``act_postprocessN`` for a transformer level: readout, tokens to a map, 1x1 conv, resample.

    Children are numbered as in the original ``nn.Sequential`` (0 readout, 3 projection, 4 resample), so the
    checkpoint's ``act_postprocess3.3.weight`` lands here.
    """

    def __init__(self, dim: int, out: int, downsample: bool):
        super().__init__()
        self.add_module("0", ProjectReadout(dim))
        self.add_module("3", nn.Conv2d(dim, out, 1))
        if downsample:
            self.add_module("4", nn.Conv2d(out, out, 3, stride=2, padding=1))

    def forward(self, tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        x = self._modules["0"](tokens).transpose(1, 2).unflatten(2, grid)
        x = self._modules["3"](x)
        return self._modules["4"](x) if "4" in self._modules else x


class MidasEncoder(nn.Module):
    def __init__(self, spec: VitSpec):
        super().__init__()
        self.spec = spec
        self.model = HybridViT(spec)
        self.act_postprocess3 = _Reassemble(spec.embed_dim, spec.reassemble[2], downsample=False)
        self.act_postprocess4 = _Reassemble(spec.embed_dim, spec.reassemble[3], downsample=True)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        m = self.model
        gh, gw = x.shape[-2] // 16, x.shape[-1] // 16
        feats = []
        h = m.patch_embed.backbone.stem(x)
        for stage in m.patch_embed.backbone.stages:
            h = stage(h)
            feats.append(h)
        tokens = m.patch_embed.proj(h).flatten(2).transpose(1, 2)
        tokens = torch.cat([m.cls_token.expand(len(x), -1, -1), tokens], 1) + _resize_pos_embed(
            m.pos_embed, gh, gw, self.spec.grid
        )
        outs = {}
        for i, blk in enumerate(m.blocks):
            tokens = blk(tokens)
            if i in self.spec.hooks[2:]:
                outs[i] = tokens
        l3 = self.act_postprocess3(outs[self.spec.hooks[2]], (gh, gw))
        l4 = self.act_postprocess4(outs[self.spec.hooks[3]], (gh, gw))
        return [feats[0], feats[1], l3, l4]


def _resize_pos_embed(pos: torch.Tensor, gh: int, gw: int, grid: int) -> torch.Tensor:
    """MiDaS: bilinear resize of the patch position embeddings to the input's grid."""
    cls, patches = pos[:, :1], pos[0, 1:]
    patches = patches.reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
    patches = F.interpolate(patches, size=(gh, gw), mode="bilinear", align_corners=False)
    return torch.cat([cls, patches.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], 1)


# --------------------------------------------------------------------------------------- DINOv2 encoder
class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)


class DinoV2(nn.Module):
    """DINOv2 ViT as Depth Anything V2 saved it (``pretrained``)."""

    def __init__(self, spec: VitSpec):
        super().__init__()
        d = spec.embed_dim
        self.spec = spec
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, spec.grid**2 + 1, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # used in DINOv2 training only
        self.patch_embed = PatchEmbed(spec.patch, d)
        self.blocks = nn.ModuleList(Block(d, spec.heads, layer_scale=True) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        gh, gw = x.shape[-2] // self.spec.patch, x.shape[-1] // self.spec.patch
        tokens = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        tokens = torch.cat([self.cls_token.expand(len(x), -1, -1), tokens], 1)
        tokens = tokens + self._pos(gh, gw)
        outs = []
        for i, blk in enumerate(self.blocks):
            tokens = blk(tokens)
            if i in self.spec.hooks:
                outs.append(self.norm(tokens)[:, 1:])
        return outs

    def _pos(self, gh: int, gw: int) -> torch.Tensor:
        """DINOv2's bicubic resize with its 0.1 offset in the scale factor."""
        g = self.spec.grid
        if gh == g and gw == g:
            return self.pos_embed
        patches = self.pos_embed[:, 1:].reshape(1, g, g, -1).permute(0, 3, 1, 2)
        scale = ((gh + 0.1) / g, (gw + 0.1) / g)
        patches = F.interpolate(patches, scale_factor=scale, mode="bicubic", align_corners=False)
        return torch.cat([self.pos_embed[:, :1], patches.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], 1)


# ------------------------------------------------------------------------------------- shared decoder
class ResidualConvUnit(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(
        self, x: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    """The fusion decoder: 3x3 convs to a common width, then four fusion blocks from coarse to fine."""

    def __init__(self, reassemble: tuple[int, ...], features: int):
        super().__init__()
        for i, c in enumerate(reassemble, 1):
            self.add_module(f"layer{i}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        for i in range(1, 5):
            self.add_module(f"refinenet{i}", FeatureFusionBlock(features))

    def fuse(self, layers: list[torch.Tensor]) -> torch.Tensor:
        l1, l2, l3, l4 = (getattr(self, f"layer{i}_rn")(x) for i, x in enumerate(layers, 1))
        p = self.refinenet4(l4, size=l3.shape[2:])
        p = self.refinenet3(p, l3, size=l2.shape[2:])
        p = self.refinenet2(p, l2, size=l1.shape[2:])
        return self.refinenet1(p, l1)


class DPTHybrid(nn.Module):
    """MiDaS DPT-Hybrid: relative inverse depth ``[B, H, W]`` (non-negative) at the input resolution."""

    def __init__(self, spec: VitSpec):
        super().__init__()
        self.spec = spec
        self.pretrained = MidasEncoder(spec)
        self.scratch = Scratch(spec.reassemble, spec.features)
        f = spec.features
        self.scratch.output_conv = nn.Sequential(
            nn.Conv2d(f, f // 2, 3, padding=1),
            _Upsample2x(),
            nn.Conv2d(f // 2, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 1, 1),
            nn.ReLU(),  # non-negative inverse depth
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scratch.output_conv(self.scratch.fuse(self.pretrained(x)))[:, 0]


class _Upsample2x(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class DepthHead(nn.Module):
    """Depth Anything V2's DPT head (``depth_head``)."""

    def __init__(self, spec: VitSpec):
        super().__init__()
        d, oc, f = spec.embed_dim, spec.reassemble, spec.features
        self.projects = nn.ModuleList(nn.Conv2d(d, c, 1) for c in oc)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], 4, stride=4),
                nn.ConvTranspose2d(oc[1], oc[1], 2, stride=2),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], 3, stride=2, padding=1),
            ]
        )
        self.scratch = Scratch(oc, f)
        self.scratch.output_conv1 = nn.Conv2d(f, f // 2, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(f // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 1, 1), nn.ReLU()
        )

    def forward(self, tokens: list[torch.Tensor], grid: tuple[int, int], patch: int) -> torch.Tensor:
        layers = [
            resize(proj(t.transpose(1, 2).unflatten(2, grid)))
            for t, proj, resize in zip(tokens, self.projects, self.resize_layers)
        ]
        x = self.scratch.output_conv1(self.scratch.fuse(layers))
        x = F.interpolate(x, size=(grid[0] * patch, grid[1] * patch), mode="bilinear", align_corners=True)
        return self.scratch.output_conv2(x)


class DepthAnythingV2(nn.Module):
    """Depth Anything V2: relative inverse depth ``[B, H, W]`` (non-negative) at the input resolution."""

    def __init__(self, spec: VitSpec):
        super().__init__()
        self.spec = spec
        self.pretrained = DinoV2(spec)
        self.depth_head = DepthHead(spec)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        grid = (x.shape[-2] // self.spec.patch, x.shape[-1] // self.spec.patch)
        return F.relu(self.depth_head(self.pretrained(x), grid, self.spec.patch))[:, 0]


def build_model(spec: VitSpec) -> nn.Module:
    """An uninitialised model of ``spec``'s family and size."""
    return DPTHybrid(spec) if spec.family == "midas-hybrid" else DepthAnythingV2(spec)


def load_model(spec: VitSpec, weights: Path) -> nn.Module:
    """Build the model and load an official checkpoint with ``strict=True``.

    Raises:
        DpsrInputError: the file is missing, unreadable, or its keys or shapes are not this model's.
    """
    weights = Path(weights)
    if not weights.is_file():
        raise DpsrInputError(f"weights file {weights} does not exist (expected the official {spec.weights_file})")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file
        # torch's own messages run to paragraphs of advice on weights_only; the type says enough.
        raise DpsrInputError(
            f"cannot read weights {weights}: not a PyTorch checkpoint of tensors ({type(exc).__name__}); "
            f"expected the official {spec.weights_file}"
        ) from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise DpsrInputError(f"{weights} does not hold a state dict")
    with torch.device("meta"):  # names and shapes only: no memory, no random init
        expected = build_model(spec).state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        raise DpsrInputError(
            f"{weights} does not match {spec.weights_file}: first missing key {missing[0] if missing else '-'}, "
            f"first unexpected key {unexpected[0] if unexpected else '-'} ({len(missing)} missing, {len(unexpected)} "
            "unexpected)"
        )
    for key, value in expected.items():
        if tuple(state[key].shape) != tuple(value.shape):
            raise DpsrInputError(f"{weights}: {key} has shape {tuple(state[key].shape)}, expected {tuple(value.shape)}")
    model = build_model(spec)
    model.load_state_dict(state, strict=True)
    return model.eval()


def preprocess(rgb: torch.Tensor, spec: VitSpec, size: int | None = None) -> torch.Tensor:
    """``[B, 3, H, W]`` RGB in [0, 1] to the model's input: resized so the shorter side is about ``size``
    (default the model's own), keeping the aspect ratio, both sides multiples of :attr:`VitSpec.multiple`,
    then normalised."""
    size = size or spec.input_size
    h, w = rgb.shape[-2:]
    scale = size / min(h, w)
    m = spec.multiple
    nh, nw = max(m, round(h * scale / m) * m), max(m, round(w * scale / m) * m)
    x = F.interpolate(rgb, size=(nh, nw), mode="bicubic", align_corners=False).clamp(0, 1)
    mean = torch.tensor(spec.mean, dtype=x.dtype).view(1, 3, 1, 1)
    std = torch.tensor(spec.std, dtype=x.dtype).view(1, 3, 1, 1)
    return (x - mean) / std
