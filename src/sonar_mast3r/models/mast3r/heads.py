"""catmlp+dpt prediction head and output post-processing (spec-mast3r-model.md §9).

One head per view: a DPT branch for 3-D points and their confidence and a token-wise MLP
for dense descriptors and their confidence, unpatchified by a ×16 pixel shuffle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from sonar_mast3r.models.mast3r.blocks import Mlp
from sonar_mast3r.models.mast3r.config import Mast3rConfig, ModeTriple
from sonar_mast3r.models.mast3r.dpt import DPTBranch


@dataclass
class HeadOutput:
    """Per-view network outputs, channel-last.

    Attributes:
        pts3d: (B, H, W, 3) points in view 1's camera frame (both heads).
        conf: (B, H, W) point confidence (>= 1 for the official modes).
        desc: (B, H, W, d) unit-norm descriptors.
        desc_conf: (B, H, W) descriptor confidence (> 0 for the official modes).
    """

    pts3d: torch.Tensor
    conf: torch.Tensor
    desc: torch.Tensor
    desc_conf: torch.Tensor


def postprocess_depth(xyz: torch.Tensor, mode: ModeTriple) -> torch.Tensor:
    """Map raw (..., 3) vectors to points; keeps direction, maps the norm (spec §9.4).

    ``exp``: ‖p‖ = e^d − 1 with d the raw norm; ``square``: d²; ``linear``: identity.
    """
    kind = mode[0]
    if kind == "linear":
        return xyz
    d = xyz.norm(dim=-1, keepdim=True)
    unit = xyz / d.clamp_min(1e-8)
    if kind == "exp":
        return unit * torch.expm1(d)
    if kind == "square":
        return unit * d.square()
    raise ValueError(f"unsupported depth mode {kind!r}")


def postprocess_conf(x: torch.Tensor, mode: ModeTriple) -> torch.Tensor:
    """Raw confidence -> [vmin, vmax]: ``exp``: vmin + e^x (clipped at vmax − vmin)."""
    kind, vmin, vmax = mode
    if kind == "exp":
        e = x.exp()
        if math.isfinite(vmax):
            e = e.clamp(max=vmax - vmin)
        return vmin + e
    if kind == "sigmoid":
        return (vmax - vmin) * torch.sigmoid(x) + vmin
    raise ValueError(f"unsupported confidence mode {kind!r}")


class CatMlpDptHead(nn.Module):
    """DPT branch (``dpt``) + descriptor MLP (``head_local_features``) for one view."""

    def __init__(self, cfg: Mast3rConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_size = cfg.patch_size
        self.desc_dim = cfg.desc_dim
        self.dpt = DPTBranch(
            dim_tokens=(cfg.enc_embed_dim, cfg.dec_embed_dim, cfg.dec_embed_dim, cfg.dec_embed_dim),
            hooks=cfg.hooks,
            layer_dims=cfg.dpt_layer_dims,
            feature_dim=cfg.dpt_feature_dim,
            last_dim=cfg.dpt_last_dim,
            num_channels=4,
            patch_size=cfg.patch_size,
        )
        idim = cfg.enc_embed_dim + cfg.dec_embed_dim
        out = (cfg.desc_dim + int(cfg.two_confs)) * cfg.patch_size**2
        self.head_local_features = Mlp(idim, int(cfg.local_mlp_ratio * idim), out)

    def _maps(
        self, tokens: Sequence[torch.Tensor], image_hw: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Channel-last DPT map (B, H, W, 4) and local-feature map (B, H, W, d + two_confs)."""
        H, W = image_hw
        P = self.patch_size
        # (B, H, W, 4) view; contiguous when the DPT runs channels-last.
        dpt = self.dpt(tokens, image_hw).permute(0, 2, 3, 1)
        cat = torch.cat((tokens[0], tokens[-1]), dim=-1)  # encoder first, then normed decoder
        local = self.head_local_features(cat)  # (B, N, F·P²), feature f at f·P² + i·P + j
        B, _, FP = local.shape
        F_ = FP // (P * P)
        # The ×P pixel shuffle, written straight to channel-last (one copy, no NCHW detour).
        local = local.view(B, H // P, W // P, F_, P, P).permute(0, 1, 4, 2, 5, 3)
        return dpt, local.reshape(B, H, W, F_)

    def raw(self, tokens: Sequence[torch.Tensor], image_hw: tuple[int, int]) -> torch.Tensor:
        """Raw (B, H, W, 4 + d + two_confs) map before post-processing (spec §9.3)."""
        return torch.cat(self._maps(tokens, image_hw), dim=-1)

    def forward(self, tokens: Sequence[torch.Tensor], image_hw: tuple[int, int]) -> HeadOutput:
        """Head-input list of (B, N, C) tokens -> :class:`HeadOutput` on the (H, W) grid."""
        dpt, local = self._maps(tokens, image_hw)
        cfg = self.cfg
        d = self.desc_dim
        pts = postprocess_depth(dpt[..., 0:3], cfg.depth_mode)
        conf = postprocess_conf(dpt[..., 3], cfg.conf_mode)
        desc = local[..., :d]
        desc = desc / desc.norm(dim=-1, keepdim=True)
        desc_conf = (
            postprocess_conf(local[..., d], cfg.desc_conf_mode) if cfg.two_confs else conf.clone()
        )
        return HeadOutput(pts3d=pts, conf=conf, desc=desc, desc_conf=desc_conf)
