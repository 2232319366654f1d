"""Keyframe factor graph: Sim(3) Gauss-Newton per connected component, and the alignment ``X``.

Follows spec-mast3r-slam §8 (ray + distance residuals, Huber-weighted, left updates, dense
Cholesky in float64) with the paper's two changes (section "Keyframe Selection and Global
Optimization"):

* every connected component of the graph is optimised on its own, with its oldest keyframe held
  fixed (MASt3R-SLAM fixes one pose for the whole graph, so a split graph gives a singular system
  and silently no update);
* afterwards the transform ``X`` with ``T_Wk ≈ X T̃_Wk`` (arm poses ≈ X · optimised poses) is
  solved per component and applied to its keyframes before the map is rendered.

Conventions: keyframe poses are camera-to-world Sim(3) 8-vectors (:mod:`.sim3`); a directed
factor (ref a, query b) compares the query pixels of b, mapped into a by ``T_a^{-1} T_b``, with the
matched pixels of a's canonical pointmap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from sonar_mast3r.fusion import sim3


@dataclass(frozen=True)
class GraphParams:
    """Backend parameters (spec §10.1 ``local_opt.*`` defaults; thresholds set by FusionConfig)."""

    max_iters: int = 10
    delta_norm: float = 1e-8
    sigma_ray: float = 0.003
    sigma_dist: float = 10.0
    huber: float = 1.345
    Q_conf: float = 1.5
    C_conf: float = 0.0
    damping: float = 1e-9
    """Relative diagonal damping added only when the undamped Cholesky fails (upstream: none)."""
    chunk: int = 8
    """Directed factors per vectorized batch (bounds memory)."""


@dataclass
class Factor:
    """A directed factor: query pixels of keyframe ``b`` matched into keyframe ``a``."""

    a: int
    b: int
    idx: torch.Tensor
    """(Nq,) int64 linear pixel index into a."""
    query_idx: torch.Tensor
    """(Nq,) int64 linear pixel index of the queries in b."""
    valid: torch.Tensor
    """(Nq,) bool match validity."""
    Q: torch.Tensor
    """(Nq,) match confidence ``sqrt(Q_a[idx] Q_b)``."""
    match_frac: float = 0.0


@dataclass
class GraphNode:
    """What the optimiser needs of a keyframe."""

    X: torch.Tensor
    """(n, 3) canonical pointmap, camera frame, metres."""
    C_mean: torch.Tensor
    """(n,) mean canonical confidence ``C / N``."""


@dataclass
class SolveReport:
    """Per-component outcome of :meth:`FactorGraph.optimize`."""

    components: list[list[int]] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    final_cost: list[float] = field(default_factory=list)
    cholesky_failures: int = 0


class FactorGraph:
    """Keyframe graph with directed factors; edges are only added by the caller (never removed)."""

    def __init__(self, params: GraphParams | None = None) -> None:
        self.params = params or GraphParams()
        self.factors: list[Factor] = []
        self.nodes: set[int] = set()

    def add_node(self, k: int) -> None:
        self.nodes.add(k)

    def add_factor(self, factor: Factor) -> None:
        self.nodes.update((factor.a, factor.b))
        self.factors.append(factor)

    def edges(self) -> list[tuple[int, int]]:
        return [(f.a, f.b) for f in self.factors]

    def components(self) -> list[list[int]]:
        """Connected components (sorted lists of keyframe ids, sorted by their first id)."""
        parent = {k: k for k in self.nodes}

        def find(k: int) -> int:
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        for f in self.factors:
            ra, rb = find(f.a), find(f.b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        comps: dict[int, list[int]] = {}
        for k in sorted(self.nodes):
            comps.setdefault(find(k), []).append(k)
        return sorted(comps.values(), key=lambda c: c[0])

    def optimize(
        self,
        poses: dict[int, torch.Tensor],
        nodes: dict[int, GraphNode],
        touching: set[int] | None = None,
    ) -> SolveReport:
        """Gauss-Newton on every component with >= 2 keyframes; updates ``poses`` in place.

        Args:
            poses: keyframe id -> (8,) float64 camera-to-world Sim(3).
            nodes: keyframe id -> :class:`GraphNode`.
            touching: only solve the components containing one of these keyframes (the others
                have not changed since their last solve); ``None`` solves all.
        """
        report = SolveReport()
        for comp in self.components():
            if touching is not None and not touching.intersection(comp):
                continue
            report.components.append(comp)
            facs = [f for f in self.factors if f.a in comp and f.b in comp]
            if len(comp) < 2 or not facs:
                report.iterations.append(0)
                report.final_cost.append(0.0)
                continue
            it, cost, fails = _solve_component(comp, facs, poses, nodes, self.params)
            report.iterations.append(it)
            report.final_cost.append(cost)
            report.cholesky_failures += fails
        return report


def factor_linear_system(
    T_a: torch.Tensor,
    T_b: torch.Tensor,
    X_a: torch.Tensor,
    X_b: torch.Tensor,
    Ca: torch.Tensor,
    Cb: torch.Tensor,
    valid: torch.Tensor,
    Q: torch.Tensor,
    params: GraphParams,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ray+distance residuals of a batch of directed factors (spec §8.4) and their normal equations.

    Args:
        T_a, T_b: (E, 8) float64 poses of the reference and query keyframes.
        X_a: (E, Nq, 3) matched reference points ``X_a[idx]``; X_b: (E, Nq, 3) query points.
        Ca, Cb: (E, Nq) mean canonical confidences at those pixels.
        valid, Q: (E, Nq) match validity and match confidence.

    Returns:
        ``H_loc`` (E, 7, 7), ``g_loc`` (E, 7) w.r.t. a left perturbation of
        ``P = T_a^{-1} T_b X_b``,
        and the robust cost (E,). Map to the poses with ``M = Ad_{T_a}^{-1}``:
        ``H_bb = Mᵀ H M = H_aa = −H_ab``, ``g_b = Mᵀ g = −g_a``.
    """
    T_ab = sim3.relative(T_a, T_b)
    P = sim3.act(T_ab, X_b.double())
    Xm = X_a.double()
    dP = P.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    dm = Xm.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    r = P / dP
    e_ray = r - Xm / dm
    e_dist = dP - dm
    ok = valid & (params.Q_conf < Q) & (Ca > params.C_conf) & (Cb > params.C_conf)
    ok = ok & torch.isfinite(P).all(-1) & torch.isfinite(Xm).all(-1)
    sq = torch.sqrt(Q.double().clamp_min(0)) * ok
    e = torch.cat((e_ray, e_dist), -1)  # (E, N, 4)
    e = torch.where(ok.unsqueeze(-1), e, torch.zeros_like(e))
    sw = torch.stack((sq / params.sigma_ray,) * 3 + (sq / params.sigma_dist,), -1)
    wr = (sw * e).abs()
    h = torch.where(wr < params.huber, torch.ones_like(wr), params.huber / wr.clamp_min(1e-12))
    w = h * sw * sw  # (E, N, 4)
    eye = torch.eye(3, dtype=P.dtype, device=P.device)
    J_ray = torch.cat(
        (
            (eye - r.unsqueeze(-1) * r.unsqueeze(-2)) / dP.unsqueeze(-1),
            -sim3.skew(r),
            torch.zeros_like(r).unsqueeze(-1),
        ),
        -1,
    )  # (E, N, 3, 7)
    J_dist = torch.cat((r, torch.zeros_like(r), dP), -1).unsqueeze(-2)  # (E, N, 1, 7)
    J = torch.cat((J_ray, J_dist), -2)  # (E, N, 4, 7)
    H = torch.einsum("enri,enr,enrj->eij", J, w, J)
    g = torch.einsum("enri,enr,enr->ei", J, w, e)
    # Huber cost per row: 0.5 x^2 inside, k|x| - 0.5 k^2 outside.
    k = params.huber
    rho = torch.where(wr < k, 0.5 * wr * wr, k * wr - 0.5 * k * k)
    return H, g, rho.sum((-1, -2))


def _gather_factor_data(
    facs: list[Factor], nodes: dict[int, GraphNode]
) -> tuple[torch.Tensor, ...]:
    Xa = torch.stack([nodes[f.a].X[f.idx] for f in facs])
    Xb = torch.stack([nodes[f.b].X[f.query_idx] for f in facs])
    Ca = torch.stack([nodes[f.a].C_mean[f.idx] for f in facs])
    Cb = torch.stack([nodes[f.b].C_mean[f.query_idx] for f in facs])
    valid = torch.stack([f.valid for f in facs])
    Q = torch.stack([f.Q for f in facs])
    return Xa, Xb, Ca, Cb, valid, Q


def _solve_component(
    comp: list[int],
    facs: list[Factor],
    poses: dict[int, torch.Tensor],
    nodes: dict[int, GraphNode],
    params: GraphParams,
) -> tuple[int, float, int]:
    fixed = comp[0]
    var = [k for k in comp if k != fixed]
    col = {k: i for i, k in enumerate(var)}
    nv = len(var)
    dev = poses[fixed].device
    groups: dict[int, list[Factor]] = {}
    for f in facs:  # factors with the same query count can be stacked
        groups.setdefault(int(f.idx.numel()), []).append(f)
    data = []
    for group in groups.values():
        for s in range(0, len(group), params.chunk):
            chunk = group[s : s + params.chunk]
            data.append((chunk, _gather_factor_data(chunk, nodes)))
    fails = 0
    cost = 0.0
    it = 0
    for it in range(1, params.max_iters + 1):  # noqa: B007
        Hg = torch.zeros(7 * nv, 7 * nv, dtype=torch.float64, device=dev)
        gg = torch.zeros(7 * nv, dtype=torch.float64, device=dev)
        cost = 0.0
        for chunk, (Xa, Xb, Ca, Cb, valid, Q) in data:
            Ta = torch.stack([poses[f.a] for f in chunk])
            Tb = torch.stack([poses[f.b] for f in chunk])
            H, g, c = factor_linear_system(Ta, Tb, Xa, Xb, Ca, Cb, valid, Q, params)
            cost += float(c.sum())
            M = sim3.adjoint_inv(Ta)
            Hbb = M.transpose(-1, -2) @ H @ M
            gb = (M.transpose(-1, -2) @ g.unsqueeze(-1))[..., 0]
            for e, f in enumerate(chunk):  # scatter 7x7 blocks (loop over factors, not pixels)
                ia, ib = col.get(f.a), col.get(f.b)
                for i, si in ((ia, -1.0), (ib, 1.0)):
                    if i is None:
                        continue
                    gg[7 * i : 7 * i + 7] += si * gb[e]
                    for j, sj in ((ia, -1.0), (ib, 1.0)):
                        if j is None:
                            continue
                        Hg[7 * i : 7 * i + 7, 7 * j : 7 * j + 7] += si * sj * Hbb[e]
        L, info = torch.linalg.cholesky_ex(Hg)
        if int(info) != 0:
            fails += 1
            lam = params.damping * float(Hg.diagonal().abs().max().clamp_min(1e-12))
            L, info = torch.linalg.cholesky_ex(
                Hg + lam * torch.eye(7 * nv, dtype=Hg.dtype, device=dev)
            )
            if int(info) != 0:
                break
        delta = torch.cholesky_solve(-gg.unsqueeze(-1), L)[:, 0]
        if not torch.isfinite(delta).all():
            break
        for k in var:
            i = col[k]
            poses[k] = sim3.retr(poses[k], delta[7 * i : 7 * i + 7])
        if float(delta.norm()) < params.delta_norm:
            break
    return it, cost, fails


def align_poses(
    T_opt: torch.Tensor,
    T_ref: torch.Tensor,
    *,
    with_scale: bool = False,
    lever: float = 0.1,
) -> torch.Tensor:
    """The transform ``X`` with ``T_ref ≈ X · T_opt`` (paper: ``T_Wk ≈ X T̃_Wk``).

    Least squares over the camera centres and, to pin the rotation down even for one keyframe or
    collinear centres, the tips of each camera's three axes at ``lever`` metres (Umeyama).

    Args:
        T_opt: (N, 8) optimised camera-to-world Sim(3) poses.
        T_ref: (N, 4, 4) or (N, 8) reference (arm) poses.
        with_scale: also fit a global scale (default: rigid X, metric scale stays the sonar's).

    Returns:
        ``X`` as a (8,) Sim(3) (scale 1 unless ``with_scale``).
    """
    if T_ref.shape[-1] == 4:
        T_ref = sim3.from_matrix(T_ref)
    T_opt = T_opt.double()
    T_ref = T_ref.double().to(T_opt.device)

    def anchor_points(T: torch.Tensor, L: float) -> torch.Tensor:
        R = sim3.quat_to_rotmat(T[:, 3:7])  # (N, 3, 3); axes are the columns
        c = T[:, :3]
        tips = c.unsqueeze(1) + L * R.transpose(-1, -2)  # (N, 3, 3)
        return torch.cat((c.unsqueeze(1), tips), 1).reshape(-1, 3)

    dst = anchor_points(T_ref, lever)
    s = 1.0
    # With a scale, the source axis tips must sit at lever / s to be exact images of the
    # reference tips; a few fixed-point rounds converge (one round when rigid).
    for _ in range(4 if with_scale else 1):
        src = anchor_points(T_opt, lever / s)
        ms, md = src.mean(0), dst.mean(0)
        a, b = src - ms, dst - md
        S = b.T @ a / src.shape[0]
        U, D, Vh = torch.linalg.svd(S)
        E = torch.eye(3, dtype=S.dtype, device=S.device)
        if torch.det(U) * torch.det(Vh) < 0:
            E[2, 2] = -1.0
        R = U @ E @ Vh
        if with_scale:
            s = float((D * E.diagonal()).sum() / a.pow(2).sum(1).mean())
    t = md - s * R @ ms
    M = torch.eye(4, dtype=torch.float64, device=T_opt.device)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return sim3.from_matrix(M)


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (rad) differences between two stacks of (N, 4, 4) rigid poses."""
    dp = np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=-1)
    Ra, Rb = T_a[:, :3, :3], T_b[:, :3, :3]
    c = (np.einsum("nij,nij->n", Ra, Rb) - 1) / 2
    return dp, np.arccos(np.clip(c, -1, 1))
