"""DPT dense-prediction branch of the MASt3R heads (spec-mast3r-model.md §9.1).

Four hooked token maps (the encoder output and three decoder outputs) are reassembled to
×4, ×2, ×1 and ×½ of the patch grid, projected to a common width, fused coarse-to-fine by
residual refinement blocks and decoded to a (B, 4, H, W) map: raw xyz and raw confidence.
Module and parameter names follow the checkpoint layout (``act_postprocess``, ``scratch``,
``head``), including the ``layer_rn`` / ``layer{k}_rn`` aliases.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch convention)
from torch import nn


def _upsample2(x: torch.Tensor) -> torch.Tensor:
    """Bilinear ×2 with align_corners=True (the reference's choice; False changes results)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class Conv1x1(nn.Conv2d):
    """1×1 convolution; on a channels-last map it runs as one matrix product over channels.

    Same parameters (``weight`` (C_out, C_in, 1, 1), ``bias``) as ``nn.Conv2d(C_in, C_out, 1)``.
    A channels-last (B, C, H, W) map is a contiguous (B, H, W, C) array, so the conv is a plain
    BLAS GEMM; PyTorch's conv dispatch sends small-batch 1×1 convs to a slow generic kernel
    on one CPU thread. Other layouts use the ordinary convolution.
    """

    def __init__(self, c_in: int, c_out: int, bias: bool = True) -> None:
        super().__init__(c_in, c_out, 1, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
            y = F.linear(x.permute(0, 2, 3, 1), self.weight.flatten(1), self.bias)
            return y.permute(0, 3, 1, 2)  # channels-last (B, C_out, H, W)
        return super().forward(x)


class ResidualConvUnit(nn.Module):
    """z + conv2(relu(conv1(relu(z)))) with 3×3 convolutions (pre-activation, no norm)."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        # In-place ReLU and residual add on fresh conv outputs: no extra full-size tensors.
        return self.conv2(self.conv1(F.relu(z)).relu_()).add_(z)


class FusionBlock(nn.Module):
    """Feature fusion: (main [+ RCU1(skip)]) -> RCU2 -> bilinear ×2 -> 1×1 conv.

    The 1×1 conv runs before the upsampling: a per-pixel affine map commutes with bilinear
    interpolation (its weights sum to one), so the result is the same up to float rounding
    and the conv sees a 4× smaller map.
    """

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.out_conv = Conv1x1(ch, ch)
        # resConfUnit1 is dead weight in the coarsest block (no skip input) but is in the
        # checkpoint, so every block owns one.
        self.resConfUnit1 = ResidualConvUnit(ch)
        self.resConfUnit2 = ResidualConvUnit(ch)

    def forward(self, main: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        s = main if skip is None else self.resConfUnit1(skip).add_(main)
        return _upsample2(self.out_conv(self.resConfUnit2(s)))


class _Scratch(nn.Module):
    """Projection convs and fusion blocks (the checkpoint's ``scratch`` namespace)."""

    def __init__(self, layer_dims: Sequence[int], feature_dim: int) -> None:
        super().__init__()
        convs = [nn.Conv2d(d, feature_dim, 3, padding=1, bias=False) for d in layer_dims]
        # The same four convs are registered under two names, exactly as in the checkpoint.
        self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn = convs
        self.layer_rn = nn.ModuleList(convs)
        self.refinenet1 = FusionBlock(feature_dim)
        self.refinenet2 = FusionBlock(feature_dim)
        self.refinenet3 = FusionBlock(feature_dim)
        self.refinenet4 = FusionBlock(feature_dim)


class Interpolate2x(nn.Module):
    """Parameter-free bilinear ×2 upsampling as a module (keeps ``head`` indices 0, 2, 4)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _upsample2(x)


class DPTBranch(nn.Module):
    """DPT decoder producing (B, num_channels, H, W) from hooked token lists.

    Args:
        dim_tokens: channel widths of the four hooked token maps.
        hooks: indices into the head-input list.
        layer_dims: reassembly widths (official 96, 192, 384, 768).
        feature_dim: fusion width (official 256).
        last_dim: width before the final 1×1 conv (official 128).
        num_channels: output channels (3 xyz + 1 confidence).
        patch_size: token stride in pixels (16).
    """

    def __init__(
        self,
        dim_tokens: Sequence[int],
        hooks: Sequence[int],
        layer_dims: Sequence[int],
        feature_dim: int,
        last_dim: int,
        num_channels: int = 4,
        patch_size: int = 16,
    ) -> None:
        super().__init__()
        self.hooks = tuple(hooks)
        self.patch_size = patch_size
        #: Memory layout of the feature maps; channels_last speeds up oneDNN/cuDNN convs.
        self.memory_format = torch.contiguous_format
        self.scratch = _Scratch(layer_dims, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, feature_dim // 2, 3, padding=1),
            Interpolate2x(),
            nn.Conv2d(feature_dim // 2, last_dim, 3, padding=1),
            nn.ReLU(inplace=True),
            Conv1x1(last_dim, num_channels),
        )
        d0, d1, d2, d3 = layer_dims
        self.act_postprocess = nn.ModuleList(
            [
                nn.Sequential(Conv1x1(dim_tokens[0], d0), nn.ConvTranspose2d(d0, d0, 4, 4)),
                nn.Sequential(Conv1x1(dim_tokens[1], d1), nn.ConvTranspose2d(d1, d1, 2, 2)),
                nn.Sequential(Conv1x1(dim_tokens[2], d2)),
                nn.Sequential(
                    Conv1x1(dim_tokens[3], d3), nn.Conv2d(d3, d3, 3, stride=2, padding=1)
                ),
            ]
        )

    def forward(self, tokens: Sequence[torch.Tensor], image_hw: tuple[int, int]) -> torch.Tensor:
        """tokens: head-input list of (B, N, C_l); image_hw = (H, W) -> (B, 4, H, W)."""
        hp, wp = image_hw[0] // self.patch_size, image_hw[1] // self.patch_size
        maps = []
        for k, hook in enumerate(self.hooks):
            t = tokens[hook]
            B, _, C = t.shape
            grid = (
                t.transpose(1, 2).reshape(B, C, hp, wp).contiguous(memory_format=self.memory_format)
            )
            maps.append(self.scratch.layer_rn[k](self.act_postprocess[k](grid)))
        sc = self.scratch
        # Coarsest path: crop (not resize) to the ×1 grid; odd grids give one extra row/column.
        p4 = sc.refinenet4(maps[3])[:, :, : maps[2].shape[2], : maps[2].shape[3]]
        p3 = sc.refinenet3(p4, maps[2])
        p2 = sc.refinenet2(p3, maps[1])
        p1 = sc.refinenet1(p2, maps[0])
        return self.head(p1)
