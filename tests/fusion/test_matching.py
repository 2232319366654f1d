"""Iterative projective matching + descriptor refinement (spec-mast3r-slam §5, §13.1)."""

from __future__ import annotations

import numpy as np
import torch

from sonar_mast3r.fusion import matching
from sonar_mast3r.io import PinholeCamera
from tests.doubles import cast_scene, look_at, world_descriptors


def _pair(W: int = 96, H: int = 72):
    cam = PinholeCamera(W, H, 0.9 * W, 0.9 * W, (W - 1) / 2, (H - 1) / 2)
    rays = cam.rays(dtype=torch.float64)
    T1 = look_at(np.array([0.0, 0.0, 0.45]), np.array([0.1, 0.0, 0.0]))
    T2 = look_at(np.array([0.03, 0.01, 0.44]), np.array([0.12, 0.01, 0.0]))
    out = []
    for T in (T1, T2):
        dw = rays @ torch.as_tensor(T[:3, :3]).T
        d = cast_scene(torch.as_tensor(T[:3, 3]), dw)
        out.append((torch.as_tensor(T), d.unsqueeze(-1) * rays))
    (T1, X1), (T2, X2c) = out
    T12 = torch.linalg.inv(T1) @ T2
    X2 = X2c @ T12[:3, :3].T + T12[:3, 3]
    Pw1 = X1 @ T1[:3, :3].T + T1[:3, 3]
    Pw2 = X2c @ T2[:3, :3].T + T2[:3, 3]
    return cam, X1, X2, world_descriptors(Pw1), world_descriptors(Pw2)


def _lm_matches():
    """LM-only matching of the analytic pair: the result, the true float pixels ``uv`` of the
    queries, the valid interior queries ``v`` and their integer matches ``est`` (u, v)."""
    cam, X1, X2, D1, D2 = _pair()
    H, W = cam.height, cam.width
    params = matching.MatchingParams(radius=0)
    res = matching.match(X1[None].float(), X2[None].float(), D1[None], D2[None], params=params)
    uv, inside = cam.project(X2.reshape(-1, 3))
    # only queries whose true match lies inside the clamped interior can converge exactly
    interior = (
        inside & (uv[:, 0] > 1.5) & (uv[:, 0] < W - 2.5) & (uv[:, 1] > 1.5) & (uv[:, 1] < H - 2.5)
    )
    v = res.valid[0] & interior
    lin = res.idx[0][v]
    return res, uv, inside, v, torch.stack((lin % W, lin // W), -1).double()


def test_iterative_projection_recovers_correspondences() -> None:
    res, uv, inside, v, est = _lm_matches()
    assert v.float().mean() > 0.6
    err = (est + 0.5 - uv[v]).abs().max(-1).values  # integer match = truncation of the float pixel
    assert (err < 1.01).float().mean() > 0.97
    assert not res.valid[0][~inside].any()


def test_descriptor_refinement_and_strided_queries() -> None:
    cam, X1, X2, D1, D2 = _pair()
    W = cam.width
    q = matching.stride_queries(cam.height, W, 3)
    res = matching.match(X1[None].float(), X2[None].float(), D1[None], D2[None], query_idx=q)
    assert res.idx.shape == (1, q.numel())
    uv, _ = cam.project(X2.reshape(-1, 3)[q])
    v = res.valid[0]
    lin = res.idx[0][v]
    est = torch.stack((lin % W, lin // W), -1).double()
    err = (est - uv[v]).norm(dim=-1)
    assert v.float().mean() > 0.5
    assert err.median() < 1.0


def test_refine_matches_finds_planted_descriptor() -> None:
    g = torch.Generator().manual_seed(0)
    D1 = torch.randn(1, 40, 50, 8, generator=g)
    D1 = D1 / D1.norm(dim=-1, keepdim=True)
    target = torch.tensor([[[31, 22]]])  # (u, v)
    D2q = D1[:, 22, 31][:, None]
    start = torch.tensor([[[27, 20]]])  # reachable on the coarse (dilation 2) lattice
    q = matching.refine_matches(D1, D2q, start, radius=3, dilation_max=2)
    assert q.tolist() == target.tolist()


def test_scharr_gradients_equal_the_cross_correlation() -> None:
    g = torch.Generator().manual_seed(1)
    R = torch.randn(2, 9, 11, 3, generator=g)
    gx, gy = matching._scharr_gradients(R)
    k = torch.tensor([[-3.0, 0, 3], [-10, 0, 10], [-3, 0, 3]]) / 32
    x = torch.nn.functional.pad(
        R.permute(0, 3, 1, 2).reshape(6, 1, 9, 11), (1, 1, 1, 1), mode="reflect"
    )
    ref_x = (
        torch.nn.functional.conv2d(x, k.view(1, 1, 3, 3)).reshape(2, 3, 9, 11).permute(0, 2, 3, 1)
    )
    ref_y = (
        torch.nn.functional.conv2d(x, k.T.reshape(1, 1, 3, 3))
        .reshape(2, 3, 9, 11)
        .permute(0, 2, 3, 1)
    )
    assert torch.allclose(gx, ref_x, atol=1e-6) and torch.allclose(gy, ref_y, atol=1e-6)


def test_lm_variants_agree_on_the_scene() -> None:
    """Bilinear-interpolant Jacobian, upstream's Scharr Jacobian, with and without the early exit:
    same validity and (up to a rare boundary pixel) the same integer matches."""
    cam, X1, X2, D1, D2 = _pair()
    q = matching.stride_queries(cam.height, cam.width, 2)
    args = (X1[None].float(), X2[None].float(), D1[None], D2[None])
    ref = matching.match(*args, query_idx=q, params=matching.MatchingParams(jacobian="scharr"))
    assert ref.valid.float().mean() > 0.6
    for params in (
        matching.MatchingParams(),
        matching.MatchingParams(freeze_step=0.0),
        matching.MatchingParams(jacobian="scharr", freeze_step=0.0),
    ):
        res = matching.match(*args, query_idx=q, params=params)
        assert torch.equal(res.valid, ref.valid)
        v = ref.valid
        assert (res.idx[v] == ref.idx[v]).float().mean() > 0.99


def test_iter_proj_batched_equals_single() -> None:
    """Batched problems (B = 2) give the per-problem results (early-exit bookkeeping per point)."""
    cam, X1, X2, _, _ = _pair()
    H, W = cam.height, cam.width
    q = matching.stride_queries(H, W, 3)
    rays = torch.stack((X1, X1.flip(1))).float()  # the second problem is mirrored
    tg = torch.stack((X2.reshape(-1, 3)[q], X2.flip(1).reshape(-1, 3)[q])).float()
    tg = tg / tg.norm(dim=-1, keepdim=True)
    p0 = torch.stack((q % W, q // W), -1).float().expand(2, -1, -1)
    p, conv = matching.iter_proj(rays, tg, p0)
    for b in range(2):
        pb, cb = matching.iter_proj(rays[b : b + 1], tg[b : b + 1], p0[b : b + 1])
        assert torch.equal(conv[b], cb[0])
        assert torch.allclose(p[b][conv[b]], pb[0][cb[0]], atol=1e-4)


def test_matches_must_be_3d_consistent() -> None:
    """Same rays, different depths: the LM converges at the query's own pixel either way,
    and the 3-D check (|X1[match] − X2| < dist_thresh = 0.1) alone decides validity: depth
    x 1.05 (about 2 cm off here) passes, depth x 1.5 (about 20 cm) fails everywhere."""
    _, X1, _, D1, _ = _pair()
    params = matching.MatchingParams(radius=0)
    args = (X1[None].float(),)
    near = matching.match(*args, (1.05 * X1)[None].float(), D1[None], D1[None], params=params)
    far = matching.match(*args, (1.5 * X1)[None].float(), D1[None], D1[None], params=params)
    assert near.valid.float().mean() > 0.9
    assert not far.valid.any()


def test_integer_match_is_the_floor_of_the_converged_pixel() -> None:
    """Upstream casts the converged float pixel to an integer by truncation: the match is
    floor(u), floor(v) of the true projection (not the nearest pixel)."""
    _, uv, _, v, est = _lm_matches()
    frac = uv[v] - est  # in [0, 1) per axis when est = floor(uv)
    ok = ((frac > -0.02) & (frac < 1.02)).all(-1)
    assert ok.float().mean() > 0.97


def test_lm_converges_from_a_distant_start() -> None:
    """Targets 6-9 pixels away from their start pixels converge within max_iter, also from a
    heavily damped start (lambda_init 1e-2, some 25x the Gauss-Newton curvature ~1/f²): the
    damping is divided by 10 after every accepted step, so it fades in a few steps."""
    W, H = 64, 48
    cam = PinholeCamera(W, H, 50.0, 50.0, (W - 1) / 2, (H - 1) / 2)
    rays = cam.rays(dtype=torch.float64).float()[None]  # (1, H, W, 3)
    g = torch.Generator().manual_seed(0)
    n = 200
    start = torch.stack(
        (
            torch.randint(12, W - 12, (n,), generator=g),
            torch.randint(12, H - 12, (n,), generator=g),
        ),
        -1,
    ).float()
    shift = torch.tensor([6.3, -4.2]) + torch.rand(n, 2, generator=g) * torch.tensor([2.0, -2.0])
    truth = start + shift
    K = torch.as_tensor(cam.K, dtype=torch.float32)
    tg = torch.cat((truth, torch.ones(n, 1)), -1) @ torch.linalg.inv(K).T
    tg = tg / tg.norm(dim=-1, keepdim=True)
    for lam in (1e-8, 1e-2):
        params = matching.MatchingParams(lambda_init=lam)
        p, conv = matching.iter_proj(rays, tg[None], start[None], params)
        assert conv.float().mean() > 0.95, lam
        assert (p[0][conv[0]] - truth[conv[0]]).abs().max() < 0.1
