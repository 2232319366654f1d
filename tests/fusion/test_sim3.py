"""Sim(3) conventions (spec-mast3r-slam §1, §13.1)."""

from __future__ import annotations

import torch

from sonar_mast3r.fusion import sim3


def _rand_xi(n: int, g: torch.Generator, s: float = 1.0) -> torch.Tensor:
    return torch.randn(n, 7, generator=g, dtype=torch.float64) * s


def test_exp_log_roundtrip_and_matrix() -> None:
    g = torch.Generator().manual_seed(0)
    xi = _rand_xi(64, g)
    xi[:8] *= 1e-8  # small-angle / small-scale branches
    xi[8:16, 6] = 0.0
    xi[16:24, 3:6] = 0.0
    xi[:, 3:6] *= 0.5  # keep |ω| < π so Log returns the same branch
    T = sim3.exp(xi)
    assert torch.allclose(sim3.log(T), xi, atol=1e-8)
    # exp agrees with the matrix exponential of the hat matrix
    hat = torch.zeros(64, 4, 4, dtype=torch.float64)
    hat[:, :3, :3] = sim3.skew(xi[:, 3:6]) + xi[:, 6, None, None] * torch.eye(
        3, dtype=torch.float64
    )
    hat[:, :3, 3] = xi[:, :3]
    assert torch.allclose(sim3.matrix(T), torch.linalg.matrix_exp(hat), atol=1e-9)
    assert torch.allclose(sim3.from_matrix(sim3.matrix(T)), T, atol=1e-9)


def test_group_ops_and_adjoint() -> None:
    g = torch.Generator().manual_seed(1)
    A, B = sim3.exp(_rand_xi(16, g)), sim3.exp(_rand_xi(16, g))
    p = torch.randn(16, 5, 3, generator=g, dtype=torch.float64)
    MA, MB = sim3.matrix(A), sim3.matrix(B)
    ph = torch.cat((p, torch.ones_like(p[..., :1])), -1)
    assert torch.allclose(sim3.act(A, p), (ph @ MA.transpose(-1, -2))[..., :3], atol=1e-9)
    assert torch.allclose(sim3.matrix(sim3.mul(A, B)), MA @ MB, atol=1e-9)
    assert torch.allclose(sim3.matrix(sim3.inv(A)), torch.linalg.inv(MA), atol=1e-9)
    xi = _rand_xi(16, g, 0.3)
    lhs = sim3.matrix(sim3.mul(sim3.mul(A, sim3.exp(xi)), sim3.inv(A)))
    rhs = sim3.matrix(sim3.exp((sim3.adjoint(A) @ xi.unsqueeze(-1))[..., 0]))
    assert torch.allclose(lhs, rhs, atol=1e-8)
    assert torch.allclose(
        sim3.adjoint_inv(A) @ sim3.adjoint(A),
        torch.eye(7, dtype=torch.float64).expand(16, 7, 7),
        atol=1e-9,
    )


def test_point_jacobian_left_perturbation() -> None:
    g = torch.Generator().manual_seed(2)
    T = sim3.exp(_rand_xi(1, g))[0]
    p = torch.randn(3, generator=g, dtype=torch.float64)
    Tp = sim3.act(T, p)
    J = sim3.point_jacobian(Tp)
    h = 1e-6
    for k in range(7):
        d = torch.zeros(7, dtype=torch.float64)
        d[k] = h
        fd = (sim3.act(sim3.retr(T, d), p) - sim3.act(sim3.retr(T, -d), p)) / (2 * h)
        assert torch.allclose(fd, J[:, k], atol=1e-6)


def test_rotmat_quat_roundtrip_all_pivots() -> None:
    g = torch.Generator().manual_seed(3)
    q = torch.randn(200, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, 3:] < 0, -q, q)
    assert torch.allclose(sim3.rotmat_to_quat(sim3.quat_to_rotmat(q)), q, atol=1e-9)
