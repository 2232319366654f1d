"""Metric scale of MASt3R pointmaps: acoustic RANSAC scale ``s_m`` and pointmap refinement ``s_p``.

Paper, section "Pair-wise Frame Processing": the optical depth ``D_O = ||X_ii||`` and the acoustic
depth ``D_A = F_D(K_i, T_Wf, V)`` (both ray lengths) are compared on the pixel subset

    Ω_D' = {(u, v) : D_O > 0, D_A > 0, both finite, C_ii > mean(C_ii)}

and the single scale ``s_m`` with ``D_A ≈ s_m D_O`` is found by RANSAC (one pixel per hypothesis,
a relative inlier threshold) followed by a least-squares refit on the inliers.

Paper, section "Pointmap-Based Scale Refinement": ``s_p = argmin ||X_k' − s_p T_kf X_f'||²`` over
the confident matches Ω_M', in closed form, with ``T_kf`` from the arm poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch


@dataclass
class ScaleEstimate:
    """Result of :func:`ransac_scale`."""

    scale: float
    """``s_m`` (NaN when fewer than ``min_pixels`` pixels are in Ω_D')."""
    inlier_ratio: float
    """Inliers / |Ω_D'| after the refit (0 when invalid)."""
    n_pixels: int
    """|Ω_D'|."""
    n_inliers: int

    @property
    def valid(self) -> bool:
        return bool(self.scale == self.scale) and self.scale > 0


def depth_subset(D_O: torch.Tensor, D_A: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Mask Ω_D' (H, W) bool from optical depth, acoustic depth and confidence, all (H, W)."""
    finite = torch.isfinite(D_O) & torch.isfinite(D_A)
    Cf = torch.where(torch.isfinite(C), C, torch.zeros_like(C))
    return finite & (D_O > 0) & (D_A > 0) & (Cf > Cf.mean())


def ransac_scale(
    D_O: torch.Tensor,
    D_A: torch.Tensor,
    C: torch.Tensor,
    *,
    rel_thresh: float = 0.05,
    iterations: int = 128,
    max_eval: int = 20000,
    min_pixels: int = 50,
    generator: torch.Generator | None = None,
) -> ScaleEstimate:
    """RANSAC estimate of ``s_m`` with ``D_A ≈ s_m D_O`` (paper eqs. for D_O, D_A, Ω_D').

    Args:
        D_O: (H, W) optical depth ``||X_ii||`` (ray length, arbitrary units).
        D_A: (H, W) acoustic depth in metres along the same rays, NaN = no hit.
        C: (H, W) pointmap confidence ``C_ii``.
        rel_thresh: a pixel is an inlier when ``|s D_O − D_A| < rel_thresh · D_A``.
        iterations: number of one-pixel hypotheses (all evaluated at once).
        max_eval: hypotheses are scored on at most this many random pixels of Ω_D'.
        min_pixels: fewer valid pixels than this gives an invalid (NaN) estimate.
        generator: torch random generator (determinism).

    Returns:
        :class:`ScaleEstimate`; the scale is the least-squares refit
        ``Σ D_O D_A / Σ D_O²`` over the inliers of the best hypothesis.
    """
    mask = depth_subset(D_O, D_A, C)
    do = D_O[mask].double()
    da = D_A[mask].double()
    n = int(do.numel())
    if n < min_pixels:
        return ScaleEstimate(float("nan"), 0.0, n, 0)
    dev = do.device
    gen_dev = generator.device if generator is not None else dev
    hyp_idx = torch.randint(n, (iterations,), generator=generator, device=gen_dev).to(dev)
    s_h = da[hyp_idx] / do[hyp_idx]  # (iterations,)
    if n > max_eval:
        ev = torch.randperm(n, generator=generator, device=gen_dev)[:max_eval].to(dev)
        do_e, da_e = do[ev], da[ev]
    else:
        do_e, da_e = do, da
    inl = (s_h[:, None] * do_e[None] - da_e[None]).abs() < rel_thresh * da_e[None]
    best = int(inl.sum(1).argmax())
    s = s_h[best]
    # Refit on all inliers (two rounds: the refit can change the inlier set slightly).
    for _ in range(2):
        m = (s * do - da).abs() < rel_thresh * da
        if int(m.sum()) == 0:
            break
        s = (do[m] * da[m]).sum() / (do[m] * do[m]).sum()
    m = (s * do - da).abs() < rel_thresh * da
    k = int(m.sum())
    return ScaleEstimate(float(s), k / n, n, k)


def refine_scale(
    X_k: torch.Tensor,
    X_f: torch.Tensor,
    T_kf: torch.Tensor,
    *,
    mode: Literal["pointmap", "paper"] = "pointmap",
    weights: torch.Tensor | None = None,
    estimator: Literal["least_squares", "median"] = "least_squares",
) -> float:
    """Closed-form scale refinement ``s_p`` between matched metric points (paper eq. for s_p).

    Args:
        X_k: (N, 3) keyframe points ``X̄_k^k'`` in the keyframe camera frame (metres).
        X_f: (N, 3) matched frame points ``X̄_f^f'`` in the frame's camera frame (metres).
        T_kf: (4, 4) rigid pose of frame f in keyframe k (``T_Wk^{-1} T_Wf``, from the arm).
        mode: ``"paper"`` minimises ``||X_k − s T_kf X_f||²`` literally (the scale also multiplies
            the arm translation); ``"pointmap"`` (default) minimises ``||X_k − T_kf (s X_f)||²``,
            i.e. it rescales only the frame's pointmap and keeps the metric arm translation.
        weights: optional (N,) non-negative weights.
        estimator: ``"least_squares"`` (the paper's) minimises the squared norm above;
            ``"median"`` takes the median ratio ``|A| / |B|`` of the two sides' distances from
            the frame's camera (``A = X_k − t``, ``B = R X_f``; paper mode: from the keyframe's,
            ``A = X_k``, ``B = T_kf X_f``) over the points with positive weight. Least squares
            with a noisy ``X_f`` is biased low (errors in the regressor shrink the slope by
            ``1 / (1 + σ²)``), and the bias compounds along a chain of keyframes; the median
            ratio is not, and ignores mismatched points.

    Returns:
        ``s_p`` (NaN for an empty or degenerate input).
    """
    if X_k.shape[0] == 0:
        return float("nan")
    T = T_kf.to(X_f.dtype)
    R, t = T[:3, :3], T[:3, 3]
    RX = X_f @ R.T
    w = torch.ones_like(X_k[:, 0]) if weights is None else weights.to(X_k.dtype)
    if mode == "paper":
        B = RX + t
        A = X_k
    else:
        B = RX
        A = X_k - t
    if estimator == "median":
        r = A.norm(dim=-1) / B.norm(dim=-1)
        ok = (w > 0) & torch.isfinite(r)
        return float(r[ok].median()) if bool(ok.any()) else float("nan")
    den = (w[:, None] * B * B).sum()
    if not torch.isfinite(den) or den <= 0:
        return float("nan")
    return float((w[:, None] * A * B).sum() / den)
