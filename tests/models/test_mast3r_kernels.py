"""The speed rewrites of the MASt3R layers equal their textbook formulas (float rounding only).

Each fast form (in-place RoPE, 1×1 conv as a GEMM, conv-before-upsample fusion, channel-last
pixel shuffle) is checked against the plain PyTorch expression it replaces, on random inputs
and in both memory layouts, so a later "optimisation" that changes results fails here first.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch convention)

from sonar_mast3r.models.mast3r import Mast3rConfig
from sonar_mast3r.models.mast3r.dpt import Conv1x1, FusionBlock
from sonar_mast3r.models.mast3r.heads import CatMlpDptHead
from sonar_mast3r.models.mast3r.rope import apply_rope, patch_positions, rope_tables

pytestmark = pytest.mark.usefixtures("one_thread")

CL = torch.channels_last


def _close(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-6) -> bool:
    return ((a - b).abs().max() / b.abs().max()).item() <= tol


@pytest.mark.parametrize("hd", [8, 64])
def test_rope_in_place_equals_rotate_half_formula(hd):
    g = torch.Generator().manual_seed(0)
    cos, sin = rope_tables(patch_positions(3, 5, 1, "cpu"), hd)
    qkv = torch.randn(2, 15, 3, 4, hd, generator=g).permute(2, 0, 3, 1, 4)  # strided q/k/v
    t = qkv[:2]
    before = t.clone()
    # Textbook form: within each half, rot([u1, u2]) = [-u2, u1]; sign folded into sin.
    q = hd // 4
    tv = t.unflatten(-1, (2, 2, q))
    rot = torch.stack((tv[..., 1, :], tv[..., 0, :]), dim=-2).flatten(-3)
    want = t * cos + rot * sin
    assert _close(apply_rope(t, cos, sin), want)
    assert torch.equal(t, before)  # the input (a view of qkv) is not modified


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_conv1x1_equals_conv2d(layout):
    g = torch.Generator().manual_seed(1)
    conv = Conv1x1(6, 5)
    ref = torch.nn.Conv2d(6, 5, 1)
    ref.load_state_dict(conv.state_dict())
    x = torch.randn(2, 6, 4, 7, generator=g)
    if layout == "channels_last":
        x = x.contiguous(memory_format=CL)
    with torch.no_grad():
        y = conv(x)
        assert _close(y, ref(x))
    assert y.is_contiguous(memory_format=CL) == (layout == "channels_last")


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("with_skip", [False, True])
def test_fusion_block_equals_upsample_then_conv(layout, with_skip):
    g = torch.Generator().manual_seed(2)
    blk = FusionBlock(4).eval()
    fmt = CL if layout == "channels_last" else torch.contiguous_format
    blk.to(memory_format=fmt)
    main = torch.randn(1, 4, 5, 6, generator=g).contiguous(memory_format=fmt)
    skip = torch.randn(1, 4, 5, 6, generator=g).contiguous(memory_format=fmt) if with_skip else None
    m0, s0 = main.clone(), None if skip is None else skip.clone()

    def rcu(u, z):
        return z + u.conv2(F.relu(u.conv1(F.relu(z))))

    with torch.no_grad():
        s = main if skip is None else main + rcu(blk.resConfUnit1, skip)
        up = F.interpolate(
            rcu(blk.resConfUnit2, s), scale_factor=2, mode="bilinear", align_corners=True
        )
        want = F.conv2d(up, blk.out_conv.weight, blk.out_conv.bias)
        assert _close(blk(main, skip), want)
    assert torch.equal(main, m0) and (skip is None or torch.equal(skip, s0))


def test_local_features_unpatchify_equals_pixel_shuffle():
    cfg = Mast3rConfig.from_dict(
        {
            "constructor_kwargs": {
                "enc_embed_dim": 32,
                "enc_depth": 1,
                "enc_num_heads": 2,
                "dec_embed_dim": 24,
                "dec_depth": 4,
                "dec_num_heads": 2,
                "output_mode": "pts3d+desc8",
                "two_confs": True,
                "desc_conf_mode": ["exp", 0, "inf"],
            },
            "dpt_overrides": {"layer_dims": [8, 8, 16, 16], "feature_dim": 8, "last_dim": 8},
        }
    )
    head = CatMlpDptHead(cfg).eval()
    g = torch.Generator().manual_seed(3)
    H, W, P = 48, 32, cfg.patch_size
    n = (H // P) * (W // P)
    tokens = [torch.randn(1, n, 32 if k == 0 else 24, generator=g) for k in range(5)]
    with torch.no_grad():
        raw = head.raw(tokens, (H, W))
        local = head.head_local_features(torch.cat((tokens[0], tokens[-1]), dim=-1))
        grid = local.transpose(1, 2).reshape(1, -1, H // P, W // P)
        want = F.pixel_shuffle(grid, P).permute(0, 2, 3, 1)
    assert raw.shape == (1, H, W, 4 + cfg.desc_dim + 1)
    assert torch.equal(raw[..., 4:], want)
