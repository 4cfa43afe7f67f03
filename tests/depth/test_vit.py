"""The ViT depth networks: official layouts, the real loader on small random models, and its errors."""

from dataclasses import replace

import pytest
import torch

from stages.common.errors import DpsrInputError
from stages.depth.vit import SPECS, VitSpec, build_model, load_model, preprocess

TINY_HYBRID = VitSpec(
    "midas-hybrid", 64, 4, 2, 16, 4, (0, 1, 2, 3), (256, 512, 64, 64), 32, resnet_layers=(1, 1, 1), input_size=64
)
TINY_DA2 = VitSpec(
    "depth-anything-v2",
    32,
    4,
    2,
    14,
    4,
    (0, 1, 2, 3),
    (8, 16, 32, 32),
    16,
    input_size=56,
    mean=(0.485, 0.456, 0.406),
    std=(0.229, 0.224, 0.225),
)


def midas_hybrid_layout() -> dict[str, tuple[int, ...]]:
    """dpt_hybrid-midas-501f0c75.pt, written out from the published architecture: timm's vit_base_resnet50_384
    (ResNetV2 stem with StdConv + GroupNorm, stages of 3/4/9 bottlenecks, ViT-B/16 with a 24x24 grid and an
    ImageNet head) under ``pretrained.model``, project readouts on blocks 8 and 11, and the DPT decoder."""
    k: dict[str, tuple[int, ...]] = {}
    m = "pretrained.model."
    k[m + "cls_token"] = (1, 1, 768)
    k[m + "pos_embed"] = (1, 577, 768)
    bb = m + "patch_embed.backbone."
    k[bb + "stem.conv.weight"] = (64, 3, 7, 7)
    k[bb + "stem.norm.weight"] = k[bb + "stem.norm.bias"] = (64,)
    cin = 64
    for s, (blocks, cout) in enumerate([(3, 256), (4, 512), (9, 1024)]):
        mid = cout // 4
        for b in range(blocks):
            p = f"{bb}stages.{s}.blocks.{b}."
            if b == 0:
                k[p + "downsample.conv.weight"] = (cout, cin, 1, 1)
                k[p + "downsample.norm.weight"] = k[p + "downsample.norm.bias"] = (cout,)
            k[p + "conv1.weight"] = (mid, cin if b == 0 else cout, 1, 1)
            k[p + "norm1.weight"] = k[p + "norm1.bias"] = (mid,)
            k[p + "conv2.weight"] = (mid, mid, 3, 3)
            k[p + "norm2.weight"] = k[p + "norm2.bias"] = (mid,)
            k[p + "conv3.weight"] = (cout, mid, 1, 1)
            k[p + "norm3.weight"] = k[p + "norm3.bias"] = (cout,)
        cin = cout
    k[m + "patch_embed.proj.weight"] = (768, 1024, 1, 1)
    k[m + "patch_embed.proj.bias"] = (768,)
    for i in range(12):
        p = f"{m}blocks.{i}."
        for norm in ("norm1", "norm2"):
            k[p + norm + ".weight"] = k[p + norm + ".bias"] = (768,)
        k[p + "attn.qkv.weight"], k[p + "attn.qkv.bias"] = (2304, 768), (2304,)
        k[p + "attn.proj.weight"], k[p + "attn.proj.bias"] = (768, 768), (768,)
        k[p + "mlp.fc1.weight"], k[p + "mlp.fc1.bias"] = (3072, 768), (3072,)
        k[p + "mlp.fc2.weight"], k[p + "mlp.fc2.bias"] = (768, 3072), (768,)
    k[m + "norm.weight"] = k[m + "norm.bias"] = (768,)
    k[m + "head.weight"], k[m + "head.bias"] = (1000, 768), (1000,)
    for level in (3, 4):
        p = f"pretrained.act_postprocess{level}."
        k[p + "0.project.0.weight"], k[p + "0.project.0.bias"] = (768, 1536), (768,)
        k[p + "3.weight"], k[p + "3.bias"] = (768, 768, 1, 1), (768,)
    k["pretrained.act_postprocess4.4.weight"], k["pretrained.act_postprocess4.4.bias"] = (768, 768, 3, 3), (768,)
    _dpt_decoder(k, "scratch.", (256, 512, 768, 768), 256)
    k["scratch.output_conv.0.weight"], k["scratch.output_conv.0.bias"] = (128, 256, 3, 3), (128,)
    k["scratch.output_conv.2.weight"], k["scratch.output_conv.2.bias"] = (32, 128, 3, 3), (32,)
    k["scratch.output_conv.4.weight"], k["scratch.output_conv.4.bias"] = (1, 32, 1, 1), (1,)
    return k


def depth_anything_v2_layout(
    dim: int, depth: int, out_channels: tuple[int, ...], features: int
) -> dict[str, tuple[int, ...]]:
    """depth_anything_v2_vit{s,b,l}.pth: DINOv2 (patch 14, 37x37 grid, LayerScale) under ``pretrained`` and the
    DPT head under ``depth_head`` (projections, resize layers, fusion, output_conv1/output_conv2)."""
    k: dict[str, tuple[int, ...]] = {
        "pretrained.cls_token": (1, 1, dim),
        "pretrained.pos_embed": (1, 1370, dim),
        "pretrained.mask_token": (1, dim),
        "pretrained.patch_embed.proj.weight": (dim, 3, 14, 14),
        "pretrained.patch_embed.proj.bias": (dim,),
        "pretrained.norm.weight": (dim,),
        "pretrained.norm.bias": (dim,),
    }
    for i in range(depth):
        p = f"pretrained.blocks.{i}."
        for norm in ("norm1", "norm2"):
            k[p + norm + ".weight"] = k[p + norm + ".bias"] = (dim,)
        k[p + "attn.qkv.weight"], k[p + "attn.qkv.bias"] = (3 * dim, dim), (3 * dim,)
        k[p + "attn.proj.weight"], k[p + "attn.proj.bias"] = (dim, dim), (dim,)
        k[p + "ls1.gamma"] = k[p + "ls2.gamma"] = (dim,)
        k[p + "mlp.fc1.weight"], k[p + "mlp.fc1.bias"] = (4 * dim, dim), (4 * dim,)
        k[p + "mlp.fc2.weight"], k[p + "mlp.fc2.bias"] = (dim, 4 * dim), (dim,)
    h = "depth_head."
    for i, c in enumerate(out_channels):
        k[f"{h}projects.{i}.weight"], k[f"{h}projects.{i}.bias"] = (c, dim, 1, 1), (c,)
    c0, c1, c3 = out_channels[0], out_channels[1], out_channels[3]
    k[h + "resize_layers.0.weight"], k[h + "resize_layers.0.bias"] = (c0, c0, 4, 4), (c0,)
    k[h + "resize_layers.1.weight"], k[h + "resize_layers.1.bias"] = (c1, c1, 2, 2), (c1,)
    k[h + "resize_layers.3.weight"], k[h + "resize_layers.3.bias"] = (c3, c3, 3, 3), (c3,)
    _dpt_decoder(k, h + "scratch.", out_channels, features)
    k[h + "scratch.output_conv1.weight"], k[h + "scratch.output_conv1.bias"] = (
        (features // 2, features, 3, 3),
        (features // 2,),
    )
    k[h + "scratch.output_conv2.0.weight"], k[h + "scratch.output_conv2.0.bias"] = (32, features // 2, 3, 3), (32,)
    k[h + "scratch.output_conv2.2.weight"], k[h + "scratch.output_conv2.2.bias"] = (1, 32, 1, 1), (1,)
    return k


def _dpt_decoder(k: dict, prefix: str, channels: tuple[int, ...], f: int) -> None:
    for i, c in enumerate(channels, 1):
        k[f"{prefix}layer{i}_rn.weight"] = (f, c, 3, 3)
    for i in range(1, 5):
        p = f"{prefix}refinenet{i}."
        k[p + "out_conv.weight"], k[p + "out_conv.bias"] = (f, f, 1, 1), (f,)
        for unit in ("resConfUnit1", "resConfUnit2"):
            for conv in ("conv1", "conv2"):
                k[f"{p}{unit}.{conv}.weight"], k[f"{p}{unit}.{conv}.bias"] = (f, f, 3, 3), (f,)


@pytest.mark.parametrize(
    "name, layout",
    [
        ("dpt-hybrid", midas_hybrid_layout),
        ("da2-vits", lambda: depth_anything_v2_layout(384, 12, (48, 96, 192, 384), 64)),
        ("da2-vitb", lambda: depth_anything_v2_layout(768, 12, (96, 192, 384, 768), 128)),
        ("da2-vitl", lambda: depth_anything_v2_layout(1024, 24, (256, 512, 1024, 1024), 256)),
    ],
)
def test_full_size_layout_is_the_official_one(name, layout):
    with torch.device("meta"):
        state = build_model(SPECS[name]).state_dict()
    expected = layout()
    assert sorted(state) == sorted(expected)
    assert {key: tuple(v.shape) for key, v in state.items()} == expected


@pytest.mark.parametrize("spec", [TINY_HYBRID, TINY_DA2], ids=["hybrid", "da2"])
def test_small_random_model_round_trips_through_the_loader(spec, tmp_path):
    torch.manual_seed(0)
    model = build_model(spec)
    with torch.no_grad():  # a non-trivial head so the output is not all zeros
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    path = tmp_path / "weights.pt"
    torch.save(model.state_dict(), path)
    loaded = load_model(spec, path)
    x = preprocess(torch.rand(2, 3, 45, 61), spec)
    assert x.shape[-2] % spec.multiple == 0 and x.shape[-1] % spec.multiple == 0
    with torch.no_grad():
        out = loaded(x)
        ref = model.eval()(x)
    assert out.shape == (2, *x.shape[-2:])
    assert torch.isfinite(out).all() and (out >= 0).all()
    assert torch.allclose(out, ref)


def test_loader_errors_name_the_problem(tmp_path):
    with pytest.raises(DpsrInputError, match="does not exist"):
        load_model(TINY_HYBRID, tmp_path / "missing.pt")
    wrong = tmp_path / "wrong.pt"
    torch.save(build_model(TINY_DA2).state_dict(), wrong)
    with pytest.raises(
        DpsrInputError, match=r"first missing key pretrained\.model\..*first unexpected key pretrained\."
    ):
        load_model(TINY_HYBRID, wrong)
    bigger = tmp_path / "bigger.pt"
    torch.save(build_model(replace(TINY_DA2, features=24)).state_dict(), bigger)
    with pytest.raises(DpsrInputError, match="has shape"):
        load_model(TINY_DA2, bigger)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DpsrInputError, match="cannot read weights"):
        load_model(TINY_DA2, junk)


def test_preprocess_keeps_aspect_and_normalises():
    spec = SPECS["dpt-hybrid"]
    x = preprocess(torch.full((1, 3, 240, 320), 0.5), spec)
    assert tuple(x.shape[-2:]) == (384, 512)
    assert torch.allclose(x, torch.zeros_like(x), atol=1e-5)  # mean 0.5, std 0.5
    assert tuple(preprocess(torch.rand(1, 3, 240, 320), SPECS["da2-vits"]).shape[-2:]) == (518, 686)
