"""Transformer building blocks of the MASt3R encoder and decoders (spec §6-§8).

Attention uses :func:`torch.nn.functional.scaled_dot_product_attention` (fused kernels on
CPU and CUDA). RoPE tables are computed once per token grid by the caller and passed in as
``(cos, sin)`` pairs, so no block recomputes them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch convention)
from torch import nn

from sonar_mast3r.models.mast3r.rope import apply_rope

Rope = tuple[torch.Tensor, torch.Tensor]


def _residual(branch: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``x + branch``, accumulated into the fresh ``branch`` tensor when dtypes allow.

    Saves one full-size allocation per residual; the block input ``x`` is never modified (the
    decoders keep every layer's output for the heads).
    """
    return branch.add_(x) if branch.dtype == x.dtype else x + branch


class Mlp(nn.Module):
    """Linear -> exact (erf) GELU -> Linear; parameter names ``fc1``, ``fc2``."""

    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out if out is not None else dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def _heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(B, N, C) -> (B, heads, N, C/heads), head-major feature split."""
    B, N, C = x.shape
    return x.view(B, N, num_heads, C // num_heads).transpose(1, 2)


def _merge(x: torch.Tensor) -> torch.Tensor:
    """(B, heads, N, d) -> (B, N, heads*d)."""
    B, h, N, d = x.shape
    return x.transpose(1, 2).reshape(B, N, h * d)


class SelfAttention(nn.Module):
    """Multi-head self-attention with RoPE-2D on q and k; one fused ``qkv`` projection."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: Rope) -> torch.Tensor:
        """x (B, N, C), rope tables (B, 1, N, d) -> (B, N, C)."""
        B, N, C = x.shape
        h = self.num_heads
        qkv = self.qkv(x).view(B, N, 3, h, C // h).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(qkv[:2], *rope).unbind(0)  # q and k rotated in one pass
        out = F.scaled_dot_product_attention(q, k, qkv[2])
        return self.proj(_merge(out))


class CrossAttention(nn.Module):
    """Multi-head cross-attention: queries from x, keys/values from the memory y."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self, x: torch.Tensor, mem_k: torch.Tensor, mem_v: torch.Tensor, rope_q: Rope, rope_k: Rope
    ) -> torch.Tensor:
        """x (B, Nq, C); memory (B, Nk, C); queries rotated with x's grid, keys with y's."""
        h = self.num_heads
        q = apply_rope(_heads(self.projq(x), h), *rope_q)
        k = apply_rope(_heads(self.projk(mem_k), h), *rope_k)
        v = _heads(self.projv(mem_v), h)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(_merge(out))


class EncoderBlock(nn.Module):
    """Pre-norm ViT block: x + SA(LN(x)); x + MLP(LN(x)) (spec §7)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, rope: Rope) -> torch.Tensor:
        x = _residual(self.attn(self.norm1(x), rope), x)
        return _residual(self.mlp(self.norm2(x)), x)


class DecoderBlock(nn.Module):
    """Decoder block: self-attention, cross-attention to the other view, MLP (spec §8)."""

    def __init__(
        self, dim: int, num_heads: int, mlp_ratio: float, eps: float, norm_mem: bool = True
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.norm3 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = nn.LayerNorm(dim, eps=eps) if norm_mem else nn.Identity()

    def forward(self, x: torch.Tensor, y: torch.Tensor, rope_x: Rope, rope_y: Rope) -> torch.Tensor:
        """Update x (B, Nx, C) given the other view's tokens y (B, Ny, C); y is not changed."""
        x = _residual(self.attn(self.norm1(x), rope_x), x)
        mem = self.norm_y(y)
        x = _residual(self.cross_attn(self.norm2(x), mem, mem, rope_x, rope_y), x)
        return _residual(self.mlp(self.norm3(x)), x)
