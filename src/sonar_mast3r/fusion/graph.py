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

Speed (CPU): the pose-independent gate of each factor is applied once per solve and only the
gated points are packed; per iteration, one GEMM per batch of factors gives their local 7x7
blocks (with the gradient and whitened cost as an 8th column), the blocks are mapped with the
adjoints and scatter-added in one call. Per-point work runs in ``GraphParams.block_dtype``
(float32 by default, as upstream's GPU kernels); poses and the system stay float64.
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
    block_dtype: str = "float32"
    """Precision of the per-point residuals, Jacobians and their 7x7 sums (upstream: float32 on
    the GPU); poses, the adjoint mapping, the assembled system and its Cholesky stay float64."""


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


def _normal_blocks(
    sR: torch.Tensor,
    t: torch.Tensor,
    Xb: torch.Tensor,
    ray_m: torch.Tensor,
    dm: torch.Tensor,
    sw: torch.Tensor,
    huber: float,
    J: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Huber-weighted normal equations of ray+distance factors (spec §8.4), one GEMM per batch.

    Points are in (factor, component, point) layout; rows whose ``sw`` is 0 contribute nothing.

    Args:
        sR, t: (E, 3, 3) and (E, 3) float64 linear part and translation of ``T_a^{-1} T_b``.
        Xb: (E, 3, N) query points of b (camera b); ray_m: (E, 3, N) unit rays and dm: (E, N)
            distances of the matched reference points of a.
        sw: (E, 4, N) whitening ``sqrt(Q)/σ`` of the 3 ray rows and the distance row.
        J: optional (E, 8, 4, N) float64 work buffer, zero where this function does not write
            (a buffer it returned to the same caller qualifies: it only rewrites those entries).

    Returns:
        ``H_loc`` (E, 7, 7), ``g_loc = Jᵀ W e`` (E, 7) w.r.t. a left perturbation of
        ``P = T_ab X_b``, and the robust cost (E,).
    """
    E, _, N = Xb.shape
    dt = Xb.dtype
    P = torch.baddbmm(t.to(dt).unsqueeze(-1), sR.to(dt), Xb)  # (E, 3, N)
    dP = P.square().sum(1).sqrt_().clamp_min_(1e-9)  # (E, N)
    u = dP.reciprocal()
    r = P * u.unsqueeze(1)
    e = torch.cat((r - ray_m, (dP - dm).unsqueeze(1)), 1)  # (E, 4, N)
    # sqrt of the IRLS weight h sw² with h = min(1, k/|sw e|) (Huber on the whitened row)
    sqw = (sw * e).abs_().reciprocal_().mul_(huber).clamp_max_(1.0).sqrt_().mul_(sw)
    # Whitened Jacobian columns (τ0..2, ω0..2, σ, then the whitened residual) x rows x points;
    # ray rows: [(I − r rᵀ)/‖P‖, −[r]_x, 0], distance row: [rᵀ, 0, ‖P‖].
    if J is None:
        J = torch.zeros(E, 8, 4, N, dtype=dt, device=P.device)
    sa = sqw[:, :3]  # (E, 3, N) ray rows
    c = sa * u.unsqueeze(1)
    Jt = J[:, :3, :3]  # (E, col j, row i, N)
    torch.mul(r.unsqueeze(2), (c * r).neg_().unsqueeze(1), out=Jt)
    Jt.diagonal(dim1=1, dim2=2).add_(c.transpose(1, 2))
    x, y, z = r.unbind(1)
    ns = sa.neg()
    torch.mul(sa[:, 0], z, out=J[:, 4, 0])
    torch.mul(ns[:, 0], y, out=J[:, 5, 0])
    torch.mul(ns[:, 1], z, out=J[:, 3, 1])
    torch.mul(sa[:, 1], x, out=J[:, 5, 1])
    torch.mul(sa[:, 2], y, out=J[:, 3, 2])
    torch.mul(ns[:, 2], x, out=J[:, 4, 2])
    s4 = sqw[:, 3]
    torch.mul(r, s4.unsqueeze(1), out=J[:, :3, 3])
    torch.mul(dP, s4, out=J[:, 6, 3])
    x2 = torch.mul(sqw, e, out=J[:, 7]).square()  # (E, 4, N) = h (sw e)²
    Jf = J.view(E, 8, 4 * N)
    A = torch.bmm(Jf, Jf.transpose(1, 2)).double()  # (E, 8, 8): [JᵀWJ, JᵀWe; ., eᵀWe]
    # Huber cost: 0.5 x² inside; k|x| − 0.5 k² = x² − 0.5 k² outside, where x² = k|sw e| ≥ k²
    cost = 0.5 * (A[:, 7, 7] + x2.sub_(huber * huber).clamp_min_(0).sum((1, 2)).double())
    return A[:, :7, :7], A[:, :7, 7], cost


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
    ok = _gate(valid, Q, Ca, Cb, params)
    Xb, ray_m, dm, sw = _pack_points(X_a, X_b, ok, Q, params)
    sR, t = _linear_part(sim3.relative(T_a, T_b))
    return _normal_blocks(sR, t, Xb, ray_m, dm, sw, params.huber)


def _linear_part(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, 8) Sim(3) -> ``s R`` (E, 3, 3) and ``t`` (E, 3)."""
    t, q, s = sim3.split(T)
    return s.unsqueeze(-1) * sim3.quat_to_rotmat(q), t


def _gate(
    valid: torch.Tensor, Q: torch.Tensor, Ca: torch.Tensor, Cb: torch.Tensor, params: GraphParams
) -> torch.Tensor:
    """Spec §8.4 validity ``valid ∧ Q > Q_conf ∧ C̄_a > C_conf ∧ C̄_b > C_conf`` (pose-free)."""
    return valid & (params.Q_conf < Q) & (Ca > params.C_conf) & (Cb > params.C_conf)


def _pack_points(
    X_a: torch.Tensor,
    X_b: torch.Tensor,
    ok: torch.Tensor,
    Q: torch.Tensor,
    params: GraphParams,
    dtype: torch.dtype = torch.float64,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pose-independent part of the factors, in the layout of :func:`_normal_blocks`.

    Args:
        X_a, X_b: (E, N, 3) matched reference and query points; ok: (E, N) gate; Q: (E, N).

    Returns:
        Xb (E, 3, N), ray_m (E, 3, N), dm (E, N), sw (E, 4, N), all of ``dtype``; gated-out
        (and non-finite) points get zero weight and zero coordinates.
    """
    Xm, Xq = X_a.double(), X_b.double()
    fin = torch.isfinite(Xm.sum(-1) + Xq.sum(-1))
    ok = ok & fin
    if not bool(fin.all()):
        Xm = torch.where(ok.unsqueeze(-1), Xm, 0.0)
        Xq = torch.where(ok.unsqueeze(-1), Xq, 0.0)
    dm = Xm.norm(dim=-1)
    ray_m = Xm / dm.clamp_min(1e-9).unsqueeze(-1)
    sq = torch.where(ok, Q.double().clamp_min(0).sqrt(), 0.0)
    sw = torch.stack((sq / params.sigma_ray,) * 3 + (sq / params.sigma_dist,), 1)
    out = (Xq.transpose(1, 2), ray_m.transpose(1, 2), dm, sw)
    return tuple(a.to(dtype).contiguous() for a in out)  # type: ignore[return-value]


def _pack_factors(
    facs: list[Factor], nodes: dict[int, GraphNode], params: GraphParams, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_pack_points` of a batch of factors, keeping only their gated points.

    The gate does not depend on the poses, so it is applied once per solve: each factor's
    gated points are gathered (in query order) into the first slots of a batch as wide as the
    largest gated count; the padding gets zero weight.
    """
    sels = []
    for f in facs:
        Ca = nodes[f.a].C_mean.index_select(0, f.idx)
        Cb = nodes[f.b].C_mean.index_select(0, f.query_idx)
        sels.append(torch.nonzero(_gate(f.valid, f.Q, Ca, Cb, params))[:, 0])
    n = max(max(int(s.numel()) for s in sels), 1)
    dev = facs[0].idx.device
    Xa = torch.zeros(len(facs), n, 3, dtype=nodes[facs[0].a].X.dtype, device=dev)
    Xb = torch.zeros_like(Xa)
    Q = torch.zeros(len(facs), n, dtype=facs[0].Q.dtype, device=dev)
    ok = torch.zeros(len(facs), n, dtype=torch.bool, device=dev)
    for e, (f, s) in enumerate(zip(facs, sels, strict=True)):
        k = int(s.numel())
        torch.index_select(nodes[f.a].X, 0, f.idx[s], out=Xa[e, :k])
        torch.index_select(nodes[f.b].X, 0, f.query_idx[s], out=Xb[e, :k])
        Q[e, :k] = f.Q[s]
        ok[e, :k] = True
    return _pack_points(Xa, Xb, ok, Q, params, dtype)


def _solve_component(
    comp: list[int],
    facs: list[Factor],
    poses: dict[int, torch.Tensor],
    nodes: dict[int, GraphNode],
    params: GraphParams,
) -> tuple[int, float, int]:
    """Gauss-Newton on one component (spec §8.5), vectorized over its directed factors.

    The gated points are packed once per call (factors of equal query count stacked, each
    batch trimmed to its largest gated count); each iteration is one GEMM per batch for the
    local 7x7 blocks, the adjoint mapping, one scatter-add of the 4 blocks per factor into the
    dense system (the fixed pose's rows go to a dropped slot) and a float64 Cholesky.
    """
    fixed = comp[0]
    var = [k for k in comp if k != fixed]
    {k: i for i, k in enumerate(var)}
    nv = len(var)
    dev = poses[fixed].device
    groups: dict[int, list[Factor]] = {}
    for f in facs:  # factors with the same query count can be stacked
        groups.setdefault(int(f.idx.numel()), []).append(f)
    bdt = getattr(torch, params.block_dtype)
    batches = []
    fa: list[int] = []
    fb: list[int] = []
    for group in groups.values():
        for s in range(0, len(group), params.chunk):
            chunk = group[s : s + params.chunk]
            packed = _pack_factors(chunk, nodes, params, bdt)
            J = torch.zeros(len(chunk), 8, 4, packed[2].shape[1], dtype=bdt, device=dev)
            batches.append((slice(len(fa), len(fa) + len(chunk)), packed, J))
            fa += [f.a for f in chunk]
            fb += [f.b for f in chunk]
    order = [fixed, *var]  # pose row i of the stacked component poses
    row = {k: i for i, k in enumerate(order)}
    ia = torch.tensor([row[k] for k in fa], device=dev)
    ib = torch.tensor([row[k] for k in fb], device=dev)
    # system slots: variable i -> i, the fixed pose -> nv (dropped)
    sa, sb = (ia - 1).remainder_(nv + 1), (ib - 1).remainder_(nv + 1)
    rows, cols = torch.cat((sa, sb, sa, sb)), torch.cat((sa, sb, sb, sa))
    gslots = torch.cat((sa, sb))
    fails = 0
    cost = 0.0
    it = 0
    eye = torch.eye(7 * nv, dtype=torch.float64, device=dev)
    T = torch.stack([poses[k] for k in order])
    for it in range(1, params.max_iters + 1):  # noqa: B007
        Ta, Tb = T.index_select(0, ia), T.index_select(0, ib)
        sR, t = _linear_part(sim3.relative(Ta, Tb))
        Hs, gs, cs = [], [], []
        for sl, (Xb, ray_m, dm, sw), J in batches:
            H, g, c = _normal_blocks(sR[sl], t[sl], Xb, ray_m, dm, sw, params.huber, J)
            Hs.append(H)
            gs.append(g)
            cs.append(c)
        H, g = torch.cat(Hs), torch.cat(gs)
        cost_t = torch.cat(cs).sum()
        Mt = sim3.adjoint_inv(Ta).transpose(-1, -2)
        Hbb = Mt @ H @ Mt.transpose(-1, -2)
        gbb = (Mt @ g.unsqueeze(-1))[..., 0]
        # H_aa = H_bb = −H_ab = −H_ba, g_a = −g_b (spec §1.4); one scatter-add of all blocks
        Hb = torch.zeros(nv + 1, nv + 1, 7, 7, dtype=torch.float64, device=dev)
        gb = torch.zeros(nv + 1, 7, dtype=torch.float64, device=dev)
        Hb.index_put_((rows, cols), torch.cat((Hbb, Hbb, -Hbb, -Hbb)), accumulate=True)
        gb.index_put_((gslots,), torch.cat((-gbb, gbb)), accumulate=True)
        cost = float(cost_t)
        Hg = Hb[:nv, :nv].permute(0, 2, 1, 3).reshape(7 * nv, 7 * nv)
        gg = gb[:nv].reshape(7 * nv)
        L, info = torch.linalg.cholesky_ex(Hg)
        if int(info) != 0:
            fails += 1
            lam = params.damping * float(Hg.diagonal().abs().max().clamp_min(1e-12))
            L, info = torch.linalg.cholesky_ex(Hg + lam * eye)
            if int(info) != 0:
                break
        delta = torch.cholesky_solve(-gg.unsqueeze(-1), L)[:, 0]
        if not torch.isfinite(delta).all():
            break
        T = torch.cat((T[:1], sim3.retr(T[1:], delta.view(nv, 7))))
        if float(delta.norm()) < params.delta_norm:
            break
    for i, k in enumerate(var):
        poses[k] = T[i + 1]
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
