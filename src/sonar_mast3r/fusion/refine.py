"""Keyframe depth consistency: a per-keyframe distortion of inverse depth fitted between keyframes.

Why: with the classical backend each keyframe's depth carries its own small distortion (the arm's
pose noise over short baselines: a scale, an offset in inverse depth and a tilt), so the fused
floor of overlapping keyframes is a stack of sheets a few centimetres apart (docs/evaluation.md).
The Sim(3) graph fits one similarity per keyframe; this step fits what it cannot.

Model (per keyframe ``k``, four parameters ``theta_k = (a, b, c, d)``), on the metric inverse
depth ``rho = 1 / z`` of each pixel with normalised coordinates ``(x, y) = K^-1 (u, v, 1)``::

    rho' = (1 + a) rho + b + c x + d y

Fit: every keyframe's confident pixels (``C > conf``), placed in the world with the final poses,
are projected into every other keyframe; the residual is that keyframe's
corrected inverse depth there (bilinear, where the four neighbours are confident) minus the
point's inverse depth in its frame. Gauss-Newton on a
Huber loss (IRLS), with analytic Jacobians, a weak prior ``prior * |theta|^2`` and a gauge term
that holds the mean of ``theta`` over the keyframes at zero: the metric scale stays the arm's.
No ground truth is used. Conventions: pinhole ``K`` of the keyframes' images, ``z`` along the
optical axis, poses camera-to-world, world in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field


class DepthRefineConfig(BaseModel):
    """Keyframe depth consistency (``docs/fusion.md``, "Depth consistency")."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="fit and apply the distortions before export")
    samples: int = Field(1500, ge=10, description="confident pixels sampled per keyframe")
    conf: float = Field(1.5, ge=0, description="pixels with C̄ > conf take part")
    huber: float = Field(0.05, gt=0, description="Huber threshold on the residual [1/m]")
    prior: float = Field(1e-3, ge=0, description="weight of |theta|^2 (per residual, averaged)")
    gauge: float = Field(10.0, gt=0, description="weight holding mean(theta) at zero")
    iterations: int = Field(6, ge=1, description="Gauss-Newton iterations")
    min_overlap: int = Field(50, ge=1, description="pairs with fewer correspondences are skipped")
    min_depth: float = Field(0.05, gt=0, description="points nearer than this [m] are ignored")
    max_step: float = Field(0.05, gt=0, description="largest change of a parameter per iteration")
    max_partners: int = Field(10, ge=1, description="keyframes each keyframe is compared with")
    seed: int = 0


@dataclass
class KeyframeDepths:
    """What the fit needs of the keyframes (``N`` keyframes of ``H x W`` pixels)."""

    z: torch.Tensor
    """Metric depth along the optical axis (N, H, W) float64."""
    valid: torch.Tensor
    """Confident, finite pixels (N, H, W) bool."""
    R: torch.Tensor
    """Camera-to-world rotations (N, 3, 3) float64."""
    t: torch.Tensor
    """Camera centres in the world (N, 3) float64, metres."""
    K: torch.Tensor
    """Pinhole intrinsics (3, 3) float64."""


@dataclass
class RefineResult:
    theta: torch.Tensor
    """(N, 4) distortion parameters (a, b, c, d) per keyframe."""
    residual_before: float
    """Median |residual| [1/m] over all correspondences before the fit."""
    residual_after: float
    """The same at the fit's last linearisation point (before its final step)."""
    pairs: int
    """Keyframe pairs with at least ``min_overlap`` correspondences."""


def _normalised(K: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(
        torch.arange(H, dtype=K.dtype, device=K.device),
        torch.arange(W, dtype=K.dtype, device=K.device),
        indexing="ij",
    )
    return (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]


def distorted_inverse_depth(
    rho: torch.Tensor, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor
) -> torch.Tensor:
    """``(1 + a) rho + b + c x + d y`` for ``theta = (a, b, c, d)`` along its first axis (one
    keyframe's (4,), or (4, N, 1, 1) against (N, H, W) inverse depths)."""
    return (1 + theta[0]) * rho + theta[1] + theta[2] * x + theta[3] * y


def apply_distortion(z: torch.Tensor, K: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Corrected depth (N, H, W) from depth ``z`` (N, H, W) and ``theta`` (N, 4)."""
    _, H, W = z.shape
    x, y = _normalised(K, H, W)
    return 1.0 / distorted_inverse_depth(1.0 / z, x, y, theta.T[..., None, None])


def fit_distortions(kd: KeyframeDepths, cfg: DepthRefineConfig | None = None) -> RefineResult:
    """Fit ``theta`` (N, 4) for consistency between overlapping keyframes (module docstring)."""
    cfg = cfg or DepthRefineConfig()
    z, valid, K = kd.z, kd.valid, kd.K
    N, H, W = z.shape
    dev, dt = z.device, z.dtype
    theta = torch.zeros(N, 4, dtype=dt, device=dev)
    if N < 2:
        return RefineResult(theta, float("nan"), float("nan"), 0)
    x, y = _normalised(K, H, W)
    xf, yf = x.reshape(-1), y.reshape(-1)
    rng = np.random.default_rng(cfg.seed)
    picks = []
    for k in range(N):
        idx = torch.nonzero(valid[k].reshape(-1)).squeeze(1)
        if len(idx) > cfg.samples:
            idx = idx[torch.as_tensor(rng.choice(len(idx), cfg.samples, replace=False), device=dev)]
        picks.append(idx)
    zf, vf = z.reshape(N, -1), valid.reshape(N, -1)
    first: float | None = None
    last = float("nan")
    n_pairs = 0
    # partners[a]: the keyframes a's points are compared with; the first iteration tries all,
    # then each keyframe keeps its max_partners best-overlapping ones (cost linear in N)
    partners: list[list[int]] = [[b for b in range(N) if b != a] for a in range(N)]
    # gauge: (1/N) sum_k theta_k = 0, as a quadratic penalty on the mean
    M = torch.kron(torch.ones(N, N, dtype=dt, device=dev), torch.eye(4, dtype=dt, device=dev))
    for it in range(cfg.iterations):
        overlap: list[list[tuple[int, int]]] = [[] for _ in range(N)]
        Hm = torch.zeros(4 * N, 4 * N, dtype=dt, device=dev)
        g = torch.zeros(4 * N, dtype=dt, device=dev)
        all_r = []
        n_pairs = 0
        count = 0
        for a in range(N):
            idx = picks[a]
            if len(idx) == 0:
                continue
            xa, ya = xf[idx], yf[idx]
            rho_a = 1.0 / zf[a, idx]
            rho_a2 = distorted_inverse_depth(rho_a, xa, ya, theta[a])
            ray = torch.stack([xa, ya, torch.ones_like(xa)], -1)
            ok_a = rho_a2 > 0
            Pw = (ray / rho_a2.clamp_min(1e-6)[:, None]) @ kd.R[a].T + kd.t[a]
            Ja = torch.stack([rho_a, torch.ones_like(xa), xa, ya], -1)
            for b in partners[a]:
                q = (Pw - kd.t[b]) @ kd.R[b]
                qz = q[:, 2]
                front = ok_a & (qz > cfg.min_depth)
                qzs = torch.where(front, qz, torch.ones_like(qz))
                xq, yq = q[:, 0] / qzs, q[:, 1] / qzs
                u = K[0, 0] * xq + K[0, 2]
                v = K[1, 1] * yq + K[1, 2]
                inside = front & (u >= 0) & (u < W - 1) & (v >= 0) & (v < H - 1)
                sel = torch.nonzero(inside).squeeze(1)
                if len(sel) < cfg.min_overlap:
                    continue
                # bilinear inverse depth of b, where all four neighbours are confident
                u0, v0 = torch.floor(u[sel]), torch.floor(v[sel])
                fu, fv = u[sel] - u0, v[sel] - v0
                p00 = (v0 * W + u0).long()
                corners = (p00, p00 + 1, p00 + W, p00 + W + 1)
                keep = vf[b, corners[0]] & vf[b, corners[1]] & vf[b, corners[2]] & vf[b, corners[3]]
                if int(keep.sum()) < cfg.min_overlap:
                    continue
                sel, fu, fv = sel[keep], fu[keep], fv[keep]
                overlap[a].append((int(keep.sum()), b))
                c = [1.0 / zf[b, idx_c[keep]] for idx_c in corners]
                rho_b = (c[0] * (1 - fu) + c[1] * fu) * (1 - fv) + (
                    c[2] * (1 - fu) + c[3] * fu
                ) * fv
                n_pairs += 1
                xb, yb = xq[sel], yq[sel]
                r = distorted_inverse_depth(rho_b, xb, yb, theta[b]) - 1.0 / qz[sel]
                # d(1/q_z)/d(rho_a') = (R_b^T R_a ray)_z / (q_z^2 rho_a'^2)
                dir_b = (ray[sel] @ kd.R[a].T) @ kd.R[b]
                dw = dir_b[:, 2] / (qz[sel] ** 2 * rho_a2[sel] ** 2)
                J = torch.cat(
                    [-dw[:, None] * Ja[sel], torch.stack([rho_b, torch.ones_like(xb), xb, yb], -1)],
                    1,
                )
                ar = r.abs()
                w = torch.where(ar <= cfg.huber, torch.ones_like(ar), cfg.huber / ar)
                cols = torch.cat(
                    [torch.arange(4 * a, 4 * a + 4), torch.arange(4 * b, 4 * b + 4)]
                ).to(dev)
                Jw = J * w[:, None]
                Hm[cols[:, None], cols[None, :]] += Jw.T @ J
                g[cols] += Jw.T @ r
                all_r.append(r)
                count += len(r)
        if it == 0:
            partners = [
                [b for _, b in sorted(o, reverse=True)[: cfg.max_partners]] for o in overlap
            ]
        if not all_r:
            break
        med = float(torch.cat(all_r).abs().median())
        first = med if first is None else first
        last = med
        n = max(count, 1)
        Hm /= n
        g /= n
        Hm += cfg.prior * torch.eye(4 * N, dtype=dt, device=dev)
        g += cfg.prior * theta.reshape(-1)
        Hm += cfg.gauge * M / N**2
        g += cfg.gauge * (M @ theta.reshape(-1)) / N**2
        step = torch.linalg.solve(Hm, -g)
        # trust region: a few per cent per iteration (the distortions are small; keeps a
        # poorly constrained keyframe from running away before its correspondences move)
        big = float(step.abs().max())
        if big > cfg.max_step:
            step = step * (cfg.max_step / big)
        theta = theta + step.reshape(N, 4)
    return RefineResult(theta, first if first is not None else float("nan"), last, n_pairs)
