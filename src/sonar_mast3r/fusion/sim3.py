"""Sim(3) in plain torch with lietorch-compatible conventions (spec-mast3r-slam §1).

Storage: a group element is an 8-vector ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, s]`` (translation,
Hamilton unit quaternion in x-y-z-w order, positive scale); it acts on points as
``T · p = s R(q) p + t``. Tangent vectors are ``ξ = [τ (3), ω (3), σ (1)]``. Updates are LEFT
retractions ``retr(T, ξ) = Exp(ξ) · T`` so every Jacobian in :mod:`sonar_mast3r.fusion.graph`
is w.r.t. a left perturbation (world frame for camera-to-world poses).

All functions broadcast over leading dimensions ``(...)`` and work on any device; use float64
for poses (the pointmaps may stay float32).
"""

from __future__ import annotations

import math

import numpy as np
import torch

EPS = 1e-6


# ----------------------------------------------------------------------------- quaternions
def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) xyzw quaternions."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        -1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (inverse of a unit quaternion), (..., 4) xyzw."""
    return torch.cat((-q[..., :3], q[..., 3:]), -1)


def quat_rotate(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Rotate points (..., 3) by unit quaternions (..., 4).

    ``u = 2 q_v × p``, ``R p = p + w u + q_v × u``.
    """
    qv, qw = q[..., :3], q[..., 3:]
    u = 2.0 * torch.cross(qv.expand_as(p), p, dim=-1)
    return p + qw * u + torch.cross(qv.expand_as(u), u, dim=-1)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw unit quaternions -> (..., 3, 3) rotation matrices."""
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ),
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) xyzw quaternions with ``w >= 0``.

    Uses the largest of the four candidate pivots per matrix (numerically stable everywhere).
    """
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack((tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]), -1)  # pivots w, x, y, z
    k = cands.argmax(-1, keepdim=True)
    r = torch.sqrt((1 + 2 * cands.gather(-1, k) - tr.unsqueeze(-1)).clamp_min(1e-12))[..., 0]
    s = 0.5 / r
    qw_piv = torch.stack(
        (
            (m[..., 2, 1] - m[..., 1, 2]) * s,
            (m[..., 0, 2] - m[..., 2, 0]) * s,
            (m[..., 1, 0] - m[..., 0, 1]) * s,
            0.5 * r,
        ),
        -1,
    )
    qx_piv = torch.stack(
        (
            0.5 * r,
            (m[..., 0, 1] + m[..., 1, 0]) * s,
            (m[..., 0, 2] + m[..., 2, 0]) * s,
            (m[..., 2, 1] - m[..., 1, 2]) * s,
        ),
        -1,
    )
    qy_piv = torch.stack(
        (
            (m[..., 0, 1] + m[..., 1, 0]) * s,
            0.5 * r,
            (m[..., 1, 2] + m[..., 2, 1]) * s,
            (m[..., 0, 2] - m[..., 2, 0]) * s,
        ),
        -1,
    )
    qz_piv = torch.stack(
        (
            (m[..., 0, 2] + m[..., 2, 0]) * s,
            (m[..., 1, 2] + m[..., 2, 1]) * s,
            0.5 * r,
            (m[..., 1, 0] - m[..., 0, 1]) * s,
        ),
        -1,
    )
    allq = torch.stack((qw_piv, qx_piv, qy_piv, qz_piv), -2)
    q = allq.gather(-2, k.unsqueeze(-1).expand(*k.shape[:-1], 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) with ``skew(a) b = a × b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), -1).reshape(*v.shape[:-1], 3, 3)


# ----------------------------------------------------------------------------- group ops
def identity(*shape: int, dtype=torch.float64, device="cpu") -> torch.Tensor:
    """Identity elements (*shape, 8)."""
    x = torch.zeros(*shape, 8, dtype=dtype, device=device)
    x[..., 6] = 1.0
    x[..., 7] = 1.0
    return x


def split(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 8) -> translation (..., 3), quaternion (..., 4), scale (..., 1)."""
    return x[..., :3], x[..., 3:7], x[..., 7:8]


def mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Composition ``a · b``: ``(t_a + s_a R_a t_b, q_a ⊗ q_b, s_a s_b)``."""
    ta, qa, sa = split(a)
    tb, qb, sb = split(b)
    return torch.cat((ta + sa * quat_rotate(qa, tb), quat_mul(qa, qb), sa * sb), -1)


def inv(x: torch.Tensor) -> torch.Tensor:
    """Inverse ``(−(1/s) Rᵀ t, q*, 1/s)``."""
    t, q, s = split(x)
    qc = quat_conj(q)
    return torch.cat((-quat_rotate(qc, t) / s, qc, 1.0 / s), -1)


def act(x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply ``x`` (..., 8) to points ``p`` (..., N, 3) (or (..., 3) with matching batch)."""
    t, q, s = split(x.to(p.dtype))
    if p.dim() == x.dim() + 1:
        t, q, s = t.unsqueeze(-2), q.unsqueeze(-2), s.unsqueeze(-2)
    return s * quat_rotate(q, p) + t


def relative(Ti: torch.Tensor, Tj: torch.Tensor) -> torch.Tensor:
    """``T_ij = T_i^{-1} T_j`` (pose of j in frame i)."""
    return mul(inv(Ti), Tj)


def matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 8) -> (..., 4, 4) ``[[sR, t], [0, 1]]``."""
    t, q, s = split(x)
    M = torch.zeros(*x.shape[:-1], 4, 4, dtype=x.dtype, device=x.device)
    M[..., :3, :3] = s.unsqueeze(-1) * quat_to_rotmat(q)
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    return M


def from_matrix(M: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(..., 4, 4) similarity ``[[sR, t], [0, 1]]`` -> (..., 8); a rigid pose gives ``s = 1``."""
    M = torch.as_tensor(M)
    if not M.is_floating_point():
        M = M.double()
    A = M[..., :3, :3]
    s = torch.linalg.det(A).abs().pow(1.0 / 3.0).unsqueeze(-1)
    q = rotmat_to_quat(A / s.unsqueeze(-1))
    return torch.cat((M[..., :3, 3], q, s), -1)


def scale(x: torch.Tensor) -> torch.Tensor:
    """Scale factors (...,)."""
    return x[..., 7]


def translation(x: torch.Tensor) -> torch.Tensor:
    """Translations (..., 3)."""
    return x[..., :3]


# ----------------------------------------------------------------------------- exp / log
def _so3_exp(w: torch.Tensor) -> torch.Tensor:
    th2 = (w * w).sum(-1, keepdim=True)
    th = th2.sqrt()
    small = th2 < 1e-6
    k = torch.where(
        small, 0.5 - th2 / 48 + th2 * th2 / 3840, torch.sin(th / 2) / th.clamp_min(1e-12)
    )
    c = torch.where(small, 1 - th2 / 8 + th2 * th2 / 384, torch.cos(th / 2))
    return torch.cat((k * w, c), -1)


def _so3_log(q: torch.Tensor) -> torch.Tensor:
    qv, qw = q[..., :3], q[..., 3:]
    n2 = (qv * qv).sum(-1, keepdim=True)
    n = n2.sqrt()
    f_small = 2 / qw - (2.0 / 3.0) * n2 / qw.pow(3)
    f_gen = 2 * torch.atan(n / qw) / n.clamp_min(1e-300)
    f_wzero = torch.sign(qw + (qw == 0).to(qw.dtype)) * math.pi / n.clamp_min(1e-300)
    f = torch.where(n2 < EPS * EPS, f_small, torch.where(qw.abs() < EPS, f_wzero, f_gen))
    return f * qv


def _W(w: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """The 3x3 matrix ``W(ω, σ) = A [ω]_x + B [ω]_x² + C I`` of spec §1.2, (..., 3, 3)."""
    th2 = (w * w).sum(-1, keepdim=True)
    th = th2.sqrt()
    s = torch.exp(sigma)
    sig_small = sigma.abs() < EPS
    th_small = th < EPS
    one = torch.ones_like(sigma)
    # σ ≈ 0
    A0 = torch.where(th_small, 0.5 * one, (1 - torch.cos(th)) / th2.clamp_min(1e-300))
    B0 = torch.where(th_small, one / 6, (th - torch.sin(th)) / (th2 * th).clamp_min(1e-300))
    C0 = one
    # σ ≠ 0
    sg = torch.where(sig_small, one, sigma)
    C1 = (s - 1) / sg
    A1s = ((sg - 1) * s + 1) / (sg * sg)
    B1s = (s * sg * sg / 2 + s - 1 - sg * s) / (sg * sg * sg)
    a, b, c = s * torch.sin(th), s * torch.cos(th), th2 + sg * sg
    thc = th.clamp_min(1e-300)
    A1g = (a * sg + (1 - b) * th) / (thc * c)
    B1g = (C1 - ((b - 1) * sg + a * th) / c) / th2.clamp_min(1e-300)
    A1 = torch.where(th_small, A1s, A1g)
    B1 = torch.where(th_small, B1s, B1g)
    A = torch.where(sig_small, A0, A1)
    B = torch.where(sig_small, B0, B1)
    C = torch.where(sig_small, C0, C1)
    Wx = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(Wx)
    return A.unsqueeze(-1) * Wx + B.unsqueeze(-1) * (Wx @ Wx) + C.unsqueeze(-1) * eye


def exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map (..., 7) ``[τ, ω, σ]`` -> (..., 8)."""
    tau, w, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6:7]
    q = _so3_exp(w)
    t = (_W(w, sigma) @ tau.unsqueeze(-1))[..., 0]
    return torch.cat((t, q, torch.exp(sigma)), -1)


def log(x: torch.Tensor) -> torch.Tensor:
    """Logarithm (..., 8) -> (..., 7)."""
    t, q, s = split(x)
    w = _so3_log(q)
    sigma = torch.log(s)
    tau = torch.linalg.solve(_W(w, sigma), t.unsqueeze(-1))[..., 0]
    return torch.cat((tau, w, sigma), -1)


def retr(x: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Left retraction ``Exp(ξ) · x``."""
    return mul(exp(xi), x)


def adjoint(x: torch.Tensor) -> torch.Tensor:
    """``Ad_T`` (..., 7, 7) with ``T Exp(ξ) T^{-1} = Exp(Ad_T ξ)`` (rows τ, ω, σ)."""
    t, q, s = split(x)
    R = quat_to_rotmat(q)
    Ad = torch.zeros(*x.shape[:-1], 7, 7, dtype=x.dtype, device=x.device)
    Ad[..., :3, :3] = s.unsqueeze(-1) * R
    Ad[..., :3, 3:6] = skew(t) @ R
    Ad[..., :3, 6] = -t
    Ad[..., 3:6, 3:6] = R
    Ad[..., 6, 6] = 1.0
    return Ad


def adjoint_inv(x: torch.Tensor) -> torch.Tensor:
    """``Ad_T^{-1} = Ad_{T^{-1}}`` (..., 7, 7)."""
    return adjoint(inv(x))


def point_jacobian(p: torch.Tensor) -> torch.Tensor:
    """``∂(Exp(ξ) p)/∂ξ`` at ξ = 0: ``[I, −[p]_x, p]``, (..., 3) -> (..., 3, 7)."""
    eye = torch.eye(3, dtype=p.dtype, device=p.device).expand(*p.shape[:-1], 3, 3)
    return torch.cat((eye, -skew(p), p.unsqueeze(-1)), -1)
