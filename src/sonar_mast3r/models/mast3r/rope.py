"""2-D rotary position embedding (spec-mast3r-model.md §5) and the patch-grid positions (§2).

A head vector of size D is split into a first half rotated with the token's row index y and
a second half rotated with its column index x. Inside each half of size M = D/2 the pair
(k, k + M/2) is rotated by the angle p·ω_k with ω_k = base^(-2k/M) ("rotate-half" layout).
"""

from __future__ import annotations

import torch


def patch_positions(hp: int, wp: int, batch: int, device: torch.device | str) -> torch.Tensor:
    """Integer (y, x) patch indices of a row-major hp x wp token grid, shape (B, hp*wp, 2)."""
    ys, xs = torch.meshgrid(
        torch.arange(hp, device=device), torch.arange(wp, device=device), indexing="ij"
    )
    pos = torch.stack((ys.reshape(-1), xs.reshape(-1)), dim=-1)
    return pos.unsqueeze(0).expand(batch, -1, -1)


def rope_tables(
    pos: torch.Tensor, head_dim: int, base: float = 100.0, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables for :func:`apply_rope`.

    Args:
        pos: (B, N, 2) integer (y, x) positions.
        head_dim: per-head dimension D (divisible by 4).
        base: frequency base b (100 for "RoPE100").
        dtype: dtype of the returned tables (angles are always computed in float32).

    Returns:
        ``(cos, sin)``, each (B, 1, N, D), broadcastable over heads.
    """
    if head_dim % 4:
        raise ValueError(f"RoPE-2D needs a head dim divisible by 4, got {head_dim}")
    half = head_dim // 2
    inv_freq = 1.0 / (
        base ** (torch.arange(0, half, 2, device=pos.device, dtype=torch.float32) / half)
    )
    # (B, N, 2, half/2) angles for (y, x); each duplicated to fill its rotate-half pair.
    ang = pos.to(torch.float32).unsqueeze(-1) * inv_freq
    ang = torch.cat((ang, ang), dim=-1).flatten(-2)  # (B, N, D): [y-part | x-part]
    # The sign of the rotate-half term is folded into the sine table: within each half,
    # rot(u) = [-u2, u1] = sign * swap(u) with sign = [-1, +1] (see :func:`apply_rope`).
    sign = torch.ones(2, 2, head_dim // 4, device=pos.device)
    sign[:, 0] = -1.0
    sin = ang.sin() * sign.flatten()
    return ang.cos().to(dtype).unsqueeze(1), sin.to(dtype).unsqueeze(1)


def apply_rope(t: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate per-head vectors ``t`` (..., N, D) with tables from :func:`rope_tables`.

    ``t * cos + rot(t) * sin`` with rot(u) = [-u2, u1] in each half; the swap of the two
    quarters of each half is one ``flip``, the minus sign lives in the sine table. The flip's
    copy is the only new tensor: sine and cosine terms are applied to it in place (half the
    memory traffic of four separate ops; same values up to the rounding of a fused add).
    """
    D = t.shape[-1]
    out = t.unflatten(-1, (2, 2, D // 4)).flip(-2).flatten(-3)
    return out.mul_(sin).addcmul_(t, cos)
