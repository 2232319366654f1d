"""Factor graph: Sim(3) GN per connected component, Jacobians, alignment X."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.fusion import graph, sim3
from tests.doubles import look_at


def _perturbed(T, g, s=0.02):
    return sim3.retr(T, torch.randn(7, generator=g, dtype=torch.float64) * s)


def test_factor_jacobian_matches_finite_differences() -> None:
    g = torch.Generator().manual_seed(0)
    Ta = _perturbed(sim3.identity(), g, 0.3)
    Tb = _perturbed(sim3.identity(), g, 0.3)
    Xb = torch.randn(1, 5, 3, generator=g, dtype=torch.float64) + torch.tensor(
        [0, 0, 2.0], dtype=torch.float64
    )
    Xa = torch.randn(1, 5, 3, generator=g, dtype=torch.float64) + torch.tensor(
        [0, 0, 2.0], dtype=torch.float64
    )
    ones = torch.ones(1, 5)
    p = graph.GraphParams(huber=1e12, Q_conf=0.0)  # no robust weight: H = JᵀWJ exactly

    def resid(Tb_):
        P = sim3.act(sim3.relative(Ta, Tb_), Xb[0])
        return torch.cat(
            (
                P / P.norm(dim=-1, keepdim=True) - Xa[0] / Xa[0].norm(dim=-1, keepdim=True),
                P.norm(dim=-1, keepdim=True) - Xa[0].norm(dim=-1, keepdim=True),
            ),
            -1,
        )

    _H, gvec, _ = graph.factor_linear_system(
        Ta[None], Tb[None], Xa, Xb, ones, ones, ones.bool(), ones, p
    )
    M = sim3.adjoint_inv(Ta)
    g_b = M.T @ gvec[0]
    # numerical gradient of 0.5 Σ w e² w.r.t. a left update of T_b
    w = torch.tensor([1 / 0.003**2] * 3 + [1 / 100.0], dtype=torch.float64)
    h = 1e-7
    num = torch.zeros(7, dtype=torch.float64)
    for k in range(7):
        d = torch.zeros(7, dtype=torch.float64)
        d[k] = h
        fp = 0.5 * (w * resid(sim3.retr(Tb, d)) ** 2).sum()
        fm = 0.5 * (w * resid(sim3.retr(Tb, -d)) ** 2).sum()
        num[k] = (fp - fm) / (2 * h)
    assert torch.allclose(g_b, num, rtol=1e-4, atol=1e-3)


def test_chain_converges_and_split_graph_solves_each_component() -> None:
    g = torch.Generator().manual_seed(1)
    # Every keyframe "sees" the same world points, so factor n <-> n is an exact match.
    Pw = torch.randn(600, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [0.2, 0.2, 0.05], dtype=torch.float64
    )
    pos = [
        (-0.1, 0, 0.45),
        (-0.06, 0.01, 0.45),
        (-0.02, 0, 0.46),
        (0.05, 0, 0.45),
        (0.09, 0.01, 0.44),
    ]
    poses = [
        sim3.from_matrix(torch.as_tensor(look_at(np.array(p), np.array([p[0] + 0.1, p[1], 0.0]))))
        for p in pos
    ]
    X = [sim3.act(sim3.inv(T), Pw) for T in poses]
    idx = torch.arange(600)
    fg = graph.FactorGraph(graph.GraphParams(max_iters=8))
    for a, b in ((0, 1), (1, 2), (0, 2), (3, 4)):  # two components: {0,1,2} and {3,4}
        fg.add_factor(
            graph.Factor(a, b, idx, idx, torch.ones(600, dtype=torch.bool), torch.full((600,), 4.0))
        )
    assert fg.components() == [[0, 1, 2], [3, 4]]
    est = {k: (poses[k] if k in (0, 3) else _perturbed(poses[k], g)) for k in range(5)}
    nodes = {k: graph.GraphNode(X[k], torch.full((600,), 5.0)) for k in range(5)}
    rep = fg.optimize(est, nodes)
    assert rep.cholesky_failures == 0 and rep.iterations[0] > 0 and rep.iterations[1] > 0
    for k in (1, 2, 4):
        err = sim3.log(sim3.relative(poses[k], est[k])).abs().max()
        assert err < 1e-6, (k, err)


def test_align_poses_recovers_transform() -> None:
    g = torch.Generator().manual_seed(2)
    T = torch.stack([_perturbed(sim3.identity(), g, 0.5) for _ in range(6)])
    T[:, 7] = 1.0
    Xtrue = sim3.exp(torch.tensor([0.1, -0.2, 0.05, 0.1, 0.2, -0.1, 0.0], dtype=torch.float64))
    ref = sim3.mul(Xtrue.expand(6, 8), T)
    Xest = graph.align_poses(T, sim3.matrix(ref))
    assert torch.allclose(sim3.matrix(Xest), sim3.matrix(Xtrue), atol=1e-9)
    # single keyframe: still well defined
    X1 = graph.align_poses(T[:1], sim3.matrix(ref[:1]))
    assert torch.allclose(sim3.matrix(X1), sim3.matrix(Xtrue), atol=1e-9)
    Xs = sim3.exp(torch.tensor([0.1, -0.2, 0.05, 0.1, 0.2, -0.1, 0.1], dtype=torch.float64))
    ref_s = sim3.mul(Xs.expand(6, 8), T)
    Xest_s = graph.align_poses(T, ref_s, with_scale=True)
    assert torch.allclose(sim3.matrix(Xest_s), sim3.matrix(Xs), atol=1e-6)


def test_packed_float32_solve_matches_float64_and_unpacked_blocks() -> None:
    """The gated packing and float32 per-point blocks change the solution only at rounding level;
    the packed normal blocks equal the unpacked ones (gated points carry zero weight)."""
    g = torch.Generator().manual_seed(3)
    Pw = torch.randn(800, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [0.2, 0.2, 0.05], dtype=torch.float64
    )
    T = [
        sim3.from_matrix(torch.as_tensor(look_at(np.array(p), np.array([p[0] + 0.1, p[1], 0.0]))))
        for p in ((-0.05, 0, 0.45), (0.0, 0.01, 0.45), (0.05, 0, 0.46))
    ]
    X = [(sim3.act(sim3.inv(t), Pw) + 0.002 * torch.randn(800, 3, generator=g)).float() for t in T]
    idx = torch.arange(800)
    valid = torch.rand(800, generator=g) > 0.3
    Q = 1.0 + 4.0 * torch.rand(800, generator=g)
    C = 1.0 + torch.rand(800, generator=g)
    nodes = {k: graph.GraphNode(X[k], C) for k in range(3)}
    sols = []
    for dtype in ("float32", "float64"):
        fg = graph.FactorGraph(graph.GraphParams(max_iters=6, block_dtype=dtype, C_conf=1.2))
        for a, b in ((0, 1), (1, 2), (0, 2)):
            fg.add_factor(graph.Factor(a, b, idx, idx, valid, Q))
        est = {
            k: (T[k] if k == 0 else _perturbed(T[k], torch.Generator().manual_seed(k)))
            for k in range(3)
        }
        fg.optimize(est, nodes)
        sols.append(est)
    for k in (1, 2):
        assert sim3.log(sim3.relative(sols[0][k], sols[1][k])).abs().max() < 1e-6
    p = graph.GraphParams(C_conf=1.2)
    fac = graph.Factor(0, 1, idx, idx, valid, Q)
    packed = graph._pack_factors([fac], nodes, p, torch.float64)
    assert packed[0].shape[-1] == int(graph._gate(valid, Q, C, C, p).sum())
    sR, t = graph._linear_part(sim3.relative(T[0], T[1])[None])
    Hp, gp, cp = graph._normal_blocks(sR, t, *packed, p.huber)
    Hu, gu, cu = graph.factor_linear_system(
        T[0][None], T[1][None], X[0][None], X[1][None], C[None], C[None], valid[None], Q[None], p
    )
    assert torch.allclose(Hp, Hu, rtol=1e-9) and torch.allclose(gp, gu, rtol=1e-9, atol=1e-9)
    assert torch.allclose(cp, cu, rtol=1e-9)


def test_huber_gradient_and_cost_match_the_robust_objective() -> None:
    """With the default Huber threshold the ray rows of these points are far outside it
    (whitened errors ~100) and the distance rows inside: the returned cost is
    Σ ρ(sw e) with ρ(x) = x²/2 (|x| <= k), k|x| − k²/2 (else), and the gradient is its
    derivative w.r.t. a left update of T_b (finite differences of an independent ρ)."""
    g = torch.Generator().manual_seed(4)
    Ta = _perturbed(sim3.identity(), g, 0.3)
    Tb = _perturbed(sim3.identity(), g, 0.3)
    off = torch.tensor([0, 0, 2.0], dtype=torch.float64)
    Xb = torch.randn(1, 6, 3, generator=g, dtype=torch.float64) + off
    Xa = torch.randn(1, 6, 3, generator=g, dtype=torch.float64) + off
    Q = torch.full((1, 6), 4.0)
    ones = torch.ones(1, 6)
    p = graph.GraphParams(Q_conf=0.0)
    k = p.huber
    sw = torch.tensor([2 / p.sigma_ray] * 3 + [2 / p.sigma_dist], dtype=torch.float64)

    def robust_cost(Tb_):
        P = sim3.act(sim3.relative(Ta, Tb_), Xb[0])
        e = torch.cat(
            (
                P / P.norm(dim=-1, keepdim=True) - Xa[0] / Xa[0].norm(dim=-1, keepdim=True),
                P.norm(dim=-1, keepdim=True) - Xa[0].norm(dim=-1, keepdim=True),
            ),
            -1,
        )
        x = (sw * e).abs()
        return torch.where(x <= k, 0.5 * x**2, k * x - 0.5 * k**2).sum(), x

    c0, x0 = robust_cost(Tb)
    assert (x0[:, :3] > 10 * k).float().mean() > 0.5 and bool((x0[:, 3] < k).all())
    _H, gvec, cost = graph.factor_linear_system(
        Ta[None], Tb[None], Xa, Xb, ones, ones, ones.bool(), Q, p
    )
    assert float(cost[0]) == pytest.approx(float(c0), rel=1e-9)
    g_b = sim3.adjoint_inv(Ta).T @ gvec[0]
    h = 1e-7
    num = torch.zeros(7, dtype=torch.float64)
    for j in range(7):
        d = torch.zeros(7, dtype=torch.float64)
        d[j] = h
        num[j] = (robust_cost(sim3.retr(Tb, d))[0] - robust_cost(sim3.retr(Tb, -d))[0]) / (2 * h)
    assert torch.allclose(g_b, num, rtol=1e-4, atol=1e-3)


def test_gate_needs_every_condition() -> None:
    """Spec §8.4: valid ∧ Q > Q_conf ∧ C̄_a > C_conf ∧ C̄_b > C_conf, one failing rule per
    point (the packed-solve test compares the packing with _gate itself)."""
    p = graph.GraphParams(Q_conf=1.5, C_conf=1.0)
    valid = torch.tensor([True, False, True, True, True])
    Q = torch.tensor([2.0, 2.0, 1.5, 2.0, 2.0])
    Ca = torch.tensor([2.0, 2.0, 2.0, 1.0, 2.0])
    Cb = torch.tensor([2.0, 2.0, 2.0, 2.0, 0.5])
    assert graph._gate(valid, Q, Ca, Cb, p).tolist() == [True, False, False, False, False]
