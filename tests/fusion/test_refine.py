"""Keyframe depth consistency (fusion.refine): recovers known distortions, keeps the gauge."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.fusion.refine import (
    DepthRefineConfig,
    KeyframeDepths,
    apply_distortion,
    distorted_inverse_depth,
    fit_distortions,
)

H, W = 48, 64
K = torch.tensor([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)


def _look_down(center: np.ndarray, tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera at ``center`` looking at the floor z = 0, tilted about its x axis."""
    a = np.radians(tilt_deg)
    R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # z forward = world -z
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return R0 @ Rx, center


def _height(x, y):
    """A bumpy floor (a plane alone would let each keyframe trade its distortion for a tilt)."""
    return 0.04 * np.sin(9 * x) * np.cos(7 * y) + 0.02 * np.cos(13 * x + 2)


def _terrain_depths(Rs, ts) -> torch.Tensor:
    """z-depth (N, H, W) of the floor ``_height`` seen by each camera (fixed-point march)."""
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    Kn = K.numpy()
    x = (u - Kn[0, 2]) / Kn[0, 0]
    y = (v - Kn[1, 2]) / Kn[1, 1]
    rays = np.stack([x, y, np.ones_like(x)], -1)
    out = []
    for R, t in zip(Rs, ts, strict=True):
        d = rays @ R.T  # world directions of z = 1 rays: the ray parameter is the camera z
        s = -t[2] / d[..., 2]
        for _ in range(60):
            p = t + s[..., None] * d
            s = (_height(p[..., 0], p[..., 1]) - t[2]) / d[..., 2]
        out.append(s)
    return torch.tensor(np.stack(out))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    Rs, ts = [], []
    for k in range(6):
        R, t = _look_down(np.array([0.05 * k - 0.12, 0.03 * (k % 2), 0.6]), 8.0 * np.sin(k))
        Rs.append(R)
        ts.append(t)
    z_true = _terrain_depths(Rs, ts)
    theta = torch.tensor(rng.normal(0, [0.03, 0.03, 0.03, 0.03], (6, 4)))
    theta -= theta.mean(0)  # the fit's gauge: mean correction zero
    return Rs, ts, z_true, theta


def test_recovers_known_distortions(scene):
    Rs, ts, z_true, theta = scene
    # distort each keyframe's depth by the inverse of theta: the fit must find theta
    x = (torch.arange(W, dtype=torch.float64) - K[0, 2]) / K[0, 0]
    y = (torch.arange(H, dtype=torch.float64) - K[1, 2]) / K[1, 1]
    xs, ys = torch.meshgrid(x, y, indexing="xy")  # (H, W)
    # the exact inverse of rho' = (1 + a) rho + b + c x + d y
    rho_obs = torch.stack(
        [
            (1.0 / z_true[k] - theta[k, 1] - theta[k, 2] * xs - theta[k, 3] * ys)
            / (1 + theta[k, 0])
            for k in range(6)
        ]
    )
    z_obs = 1.0 / rho_obs
    kd = KeyframeDepths(
        z_obs,
        torch.ones_like(z_obs, dtype=torch.bool),
        torch.tensor(np.stack(Rs)),
        torch.tensor(np.stack(ts)),
        K,
    )
    res = fit_distortions(kd, DepthRefineConfig(prior=0.0, iterations=10))
    assert res.pairs >= 20
    assert res.residual_after < 0.05 * res.residual_before
    torch.testing.assert_close(res.theta, theta, atol=2e-3, rtol=0)
    z_fixed = apply_distortion(z_obs, K, res.theta)
    assert (z_fixed - z_true).abs().max() < 2e-3  # metres, at 0.6 m


def test_consistent_depths_stay_put(scene):
    Rs, ts, z_true, _ = scene
    kd = KeyframeDepths(
        z_true,
        torch.ones_like(z_true, dtype=torch.bool),
        torch.tensor(np.stack(Rs)),
        torch.tensor(np.stack(ts)),
        K,
    )
    res = fit_distortions(kd)
    assert res.residual_before < 1e-3
    assert res.theta.abs().max() < 2e-3  # nearest-pixel lookups on a sloped depth
    assert (
        fit_distortions(KeyframeDepths(z_true[:1], kd.valid[:1], kd.R[:1], kd.t[:1], K)).pairs == 0
    )


def test_distortion_model():
    rho = torch.tensor([2.0])
    th = torch.tensor([0.1, 0.05, 0.2, -0.1], dtype=torch.float64)
    got = distorted_inverse_depth(rho, torch.tensor([0.5]), torch.tensor([1.0]), th)
    assert float(got) == pytest.approx(1.1 * 2.0 + 0.05 + 0.1 - 0.1)
