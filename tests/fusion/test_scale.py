"""Acoustic RANSAC scale s_m and closed-form refinement s_p."""

from __future__ import annotations

import math

import torch

from sonar_mast3r.fusion import scale


def test_ransac_scale_with_outliers_and_missing_acoustic() -> None:
    g = torch.Generator().manual_seed(0)
    H, W = 48, 64
    D_true = 0.4 + torch.rand(H, W, generator=g)
    s_true = 0.37
    D_O = D_true / s_true
    D_A = D_true * (1 + 0.01 * torch.randn(H, W, generator=g))
    out = torch.rand(H, W, generator=g) < 0.3  # 30 % gross outliers (e.g. voxel bias, wrong hit)
    D_A[out] = D_A[out] * (0.3 + torch.rand(int(out.sum()), generator=g))
    D_A[:, :10] = float("nan")  # no acoustic hit
    C = 1 + 3 * torch.rand(H, W, generator=g)
    est = scale.ransac_scale(D_O, D_A, C, generator=g)
    assert est.valid
    assert abs(est.scale / s_true - 1) < 0.005
    assert 0.5 < est.inlier_ratio < 0.85
    mask = scale.depth_subset(D_O, D_A, C)
    assert not mask[:, :10].any() and not mask[C.mean() >= C].any()


def test_ransac_scale_invalid_without_pixels() -> None:
    D = torch.ones(8, 8)
    est = scale.ransac_scale(D, torch.full((8, 8), float("nan")), D)
    assert not est.valid and math.isnan(est.scale) and est.n_pixels == 0


def test_refine_scale_modes() -> None:
    g = torch.Generator().manual_seed(1)
    X_f = torch.randn(500, 3, generator=g, dtype=torch.float64) + torch.tensor(
        [0, 0, 1.0], dtype=torch.float64
    )
    T = torch.eye(4, dtype=torch.float64)
    c, s_ = math.cos(0.3), math.sin(0.3)
    T[:3, :3] = torch.tensor([[c, -s_, 0], [s_, c, 0], [0, 0, 1]], dtype=torch.float64)
    T[:3, 3] = torch.tensor([0.1, -0.05, 0.02], dtype=torch.float64)
    X_k = (1.08 * X_f) @ T[:3, :3].T + T[:3, 3]
    assert abs(scale.refine_scale(X_k, X_f, T) - 1.08) < 1e-9
    X_k2 = 0.9 * (X_f @ T[:3, :3].T + T[:3, 3])
    assert abs(scale.refine_scale(X_k2, X_f, T, mode="paper") - 0.9) < 1e-9
    assert math.isnan(scale.refine_scale(X_k[:0], X_f[:0], T))
    for mode, Xk in (("pointmap", X_k), ("paper", X_k2)):
        exact = scale.refine_scale(Xk, X_f, T, mode=mode, estimator="median")
        assert abs(exact - (1.08 if mode == "pointmap" else 0.9)) < 1e-9


def test_median_refinement_is_not_biased_by_depth_noise() -> None:
    """20 % depth noise on the frame's points: least squares shrinks s_p by ~1 / (1 + 0.2²),
    the median distance ratio does not; mismatched points do not move it either."""
    g = torch.Generator().manual_seed(2)
    n = 4000
    X_f = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.2
    X_f[:, 2] += 1.0
    T = torch.eye(4, dtype=torch.float64)
    X_k = 1.08 * X_f  # pointmap mode, identity pose: X_k = s X_f
    noisy = X_f * (1 + 0.2 * torch.randn(n, 1, generator=g, dtype=torch.float64))
    ls = scale.refine_scale(X_k, noisy, T)
    med = scale.refine_scale(X_k, noisy, T, estimator="median")
    assert ls < 1.08 * 0.975 and abs(med - 1.08) < 0.01
    # 10 % mismatches, each a factor 1/2..2 off along its ray
    noisy[:400] *= torch.exp(
        torch.empty(400, 1, dtype=torch.float64).uniform_(-0.7, 0.7, generator=g)
    )
    assert abs(scale.refine_scale(X_k, noisy, T, estimator="median") - 1.08) < 0.015
    assert scale.refine_scale(X_k, noisy, T) < ls  # least squares falls further
    # weights: only the points with positive weight count
    X_k2 = X_k.clone()
    X_k2[:400] = 1.3 * X_f[:400]
    w = torch.zeros(n, dtype=torch.float64)
    w[:400] = 1
    assert abs(scale.refine_scale(X_k2, X_f, T, weights=w, estimator="median") - 1.3) < 1e-9


def test_depth_subset_drops_non_positive_depths_and_low_confidence() -> None:
    """Ω_D' needs D_O > 0 and D_A > 0 (both finite) and C above its mean; NaN confidence
    counts as 0. Hand-made pixels, one per rule."""
    nan = float("nan")
    D_O = torch.tensor([[1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0]])
    D_A = torch.tensor([[1.0, 0.0, -0.5, 1.0, nan, 1.0, 1.0, 2.0]])
    C = torch.tensor([[3.0, 3.0, 3.0, 3.0, 3.0, 1.0, nan, 3.0]])  # finite mean 19 / 8 = 2.375
    mask = scale.depth_subset(D_O, D_A, C)
    assert mask.tolist() == [[True, False, False, False, False, False, False, True]]
