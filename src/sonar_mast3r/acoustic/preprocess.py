"""OASIS sonar preprocessing: per-row z-score thresholding in polar space.

Follows ``shared/data/oasis_tank/README.md`` ("2. Preprocessing", steps 3-4), batched:

1. background statistics: mean ``m_bg`` and population std ``s_bg`` over the nearest
   ``empty_ranges`` polar rows (all beams);
2. a row is *gated in* when its maximum exceeds ``m_bg + gate_sigma * s_bg``;
3. for a gated row ``r``, mean and std over rows ``[max(0, r - w), min(R, r + w))`` (all beams,
   the published half-open window), each raised to at least the background value;
4. a pixel is a return when ``(value - mean) / std >= occupancy_threshold``.

Statistics use float64 with exact integer window sums (cumulative sums over rows), so the
decisions agree with the published numpy loop.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field


class PreprocessConfig(BaseModel):
    """Parameters of the z-score thresholding (published OASIS values as defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    range_window: int = Field(20, gt=0, description="rows on each side for local statistics")
    empty_ranges: int = Field(10, gt=0, description="nearest rows used as the background")
    occupancy_threshold: float = Field(1.0, description="z-score needed to mark a return")
    gate_sigma: float = Field(2.0, ge=0.0, description="row gate: max > m_bg + k * s_bg")


def zscore_threshold(polar: torch.Tensor, config: PreprocessConfig | None = None) -> torch.Tensor:
    """Binary returns of polar sonar images.

    Args:
        polar: (B, R, N) intensities (uint8 or float), row 0 = nearest range.
        config: thresholding parameters (defaults: the published ones).

    Returns:
        bool (B, R, N): True where a pixel is a return.
    """
    cfg = config or PreprocessConfig()
    if polar.ndim != 3:
        raise ValueError(f"polar images must be (B, R, N), got {tuple(polar.shape)}")
    b, n_rows, n_beams = polar.shape
    integer = polar.dtype == torch.uint8
    # Integer images: exact int64 window sums, and the per-row decision is evaluated once per
    # possible value 0..255 (same float64 formula), then looked up: cheap and identical.
    x = polar.to(torch.int64 if integer else torch.float64)
    e = min(cfg.empty_ranges, n_rows)
    bg = x[:, :e].reshape(b, -1).to(torch.float64)
    bg_mean = bg.mean(1)
    bg_std = bg.std(1, correction=0)

    row_sum = x.sum(2)
    row_sq = (x * x).sum(2)
    zero = torch.zeros((b, 1), dtype=x.dtype, device=x.device)
    cs = torch.cat((zero, row_sum.cumsum(1)), 1)
    cs2 = torch.cat((zero, row_sq.cumsum(1)), 1)
    r = torch.arange(n_rows, device=x.device)
    lo = (r - cfg.range_window).clamp_min(0)
    hi = (r + cfg.range_window).clamp_max(n_rows)
    count = ((hi - lo) * n_beams).to(torch.float64)
    s1 = (cs[:, hi] - cs[:, lo]).to(torch.float64)
    s2 = (cs2[:, hi] - cs2[:, lo]).to(torch.float64)
    mean = s1 / count
    var = ((s2 - s1 * mean) / count).clamp_min(0.0)
    std = var.sqrt()
    mean = torch.maximum(mean, bg_mean[:, None])
    std = torch.maximum(std, bg_std[:, None])

    gate = polar.amax(2).to(torch.float64) > (bg_mean + cfg.gate_sigma * bg_std)[:, None]
    thr = cfg.occupancy_threshold
    if integer:
        values = torch.arange(256, dtype=torch.float64, device=x.device)
        # std 0 -> inf / nan; nan compares False, as in the published loop
        passes = (values - mean[:, :, None]) / std[:, :, None] >= thr  # (B, R, 256)
        lowest = 256 - passes.sum(-1)  # the decision is monotone in the value
        ok = gate & (lowest < 256)
        return (polar >= lowest.clamp_max(255).to(torch.uint8)[:, :, None]) & ok[:, :, None]
    z = (x - mean[:, :, None]) / std[:, :, None]
    return (z >= thr) & gate[:, :, None]


def row_thresholds(
    polar: torch.Tensor, config: PreprocessConfig | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row intensity thresholds equivalent to :func:`zscore_threshold`, for fast lookups.

    A pixel of row ``r`` is a return when ``value >= thr[r]`` and ``gate[r]``, with
    ``thr = mean + occupancy_threshold * std`` (float32 statistics; a zero std is nudged so
    that only values above the mean pass, as the division would decide).

    Args:
        polar: (B, R, N) intensities, row 0 = nearest range.

    Returns:
        thr float32 (B, R), gate bool (B, R).
    """
    x = polar.float()
    return thresholds_from_row_stats(
        x.sum(2),
        torch.linalg.vector_norm(x, dim=2).square(),
        polar.amax(2).float(),
        polar.shape[2],
        config,
    )


def thresholds_from_row_stats(
    row_sum: torch.Tensor,
    row_sq: torch.Tensor,
    row_max: torch.Tensor,
    n_beams: int,
    config: PreprocessConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`row_thresholds` from per-row statistics of the polar images: float32 (B, R)
    sums, sums of squares and maxima over the ``n_beams`` beams of each row (callers that
    gather the polar images themselves reduce them in the same pass)."""
    cfg = config or PreprocessConfig()
    b, n_rows = row_sum.shape
    e = min(cfg.empty_ranges, n_rows)
    bg_mean = row_sum[:, :e].sum(1) / (e * n_beams)
    bg_var = (row_sq[:, :e].sum(1) / (e * n_beams) - bg_mean**2).clamp_min(0.0)
    bg_std = bg_var.sqrt()
    zero = torch.zeros((b, 1), dtype=torch.float64, device=row_sum.device)
    cs = torch.cat((zero, row_sum.double().cumsum(1)), 1)
    cs2 = torch.cat((zero, row_sq.double().cumsum(1)), 1)
    r = torch.arange(n_rows, device=row_sum.device)
    lo = (r - cfg.range_window).clamp_min(0)
    hi = (r + cfg.range_window).clamp_max(n_rows)
    count = ((hi - lo) * n_beams).to(torch.float64)
    mean = (cs[:, hi] - cs[:, lo]) / count
    std = ((cs2[:, hi] - cs2[:, lo]) / count - mean * mean).clamp_min(0.0).sqrt()
    mean = torch.maximum(mean.float(), bg_mean[:, None])
    std = torch.maximum(std.float(), bg_std[:, None])
    tiny = torch.finfo(torch.float32).eps * mean.abs().clamp_min(1.0)
    thr = mean + cfg.occupancy_threshold * torch.where(std > 0, std, tiny)
    gate = row_max > (bg_mean + cfg.gate_sigma * bg_std)[:, None]
    return thr, gate
