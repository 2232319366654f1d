"""Projective data association: iterative projective matching + descriptor refinement.

Follows spec-mast3r-slam §5 in vectorized torch (one code path on CPU and CUDA). For every query
point ``X2_n`` (image 2's pixels expressed in camera 1) find the pixel of image 1 whose ray best
matches the query's ray, by a per-point Levenberg-Marquardt on the pixel coordinate (§5.2), check
3-D consistency (§5.3), then refine the match in a dilated window by descriptor correlation (§5.4).

Pixels: linear index ``m = u + W v``; integer coordinates are pixel centres.

Deviation from upstream, for CPU speed: the query set may be a subset of image 2's pixels
(``query_idx``, e.g. a regular stride); results are only computed for those queries.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812


@dataclass(frozen=True)
class MatchingParams:
    """Parameters of :func:`match` (spec §5.5 defaults)."""

    max_iter: int = 10
    lambda_init: float = 1e-8
    convergence_thresh: float = 1e-6
    dist_thresh: float = 0.1
    radius: int = 3
    dilation_max: int = 5


@dataclass
class MatchResult:
    """Matches for the queries of image 2 into image 1 (batched)."""

    idx: torch.Tensor
    """(B, Nq) int64 linear pixel index into image 1."""
    valid: torch.Tensor
    """(B, Nq) bool: converged and 3-D consistent (decided before descriptor refinement)."""
    query_idx: torch.Tensor
    """(Nq,) int64 linear pixel index of each query in image 2."""


def _scharr_gradients(R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scharr/32 x and y gradients of (B, H, W, C), reflect padding; returns two (B, H, W, C).

    Same values as cross-correlating with ``[[-3, 0, 3], [-10, 0, 10], [-3, 0, 3]] / 32`` (and its
    transpose), written as shifted differences: ~4x cheaper than ``conv2d`` on a CPU.
    """
    x = F.pad(R.permute(0, 3, 1, 2), (1, 1, 1, 1), mode="reflect")  # (B, C, H+2, W+2)
    dx = x[..., 2:] - x[..., :-2]
    gx = (3.0 * (dx[..., :-2, :] + dx[..., 2:, :]) + 10.0 * dx[..., 1:-1, :]) / 32.0
    dy = x[..., 2:, :] - x[..., :-2, :]
    gy = (3.0 * (dy[..., :-2] + dy[..., 2:]) + 10.0 * dy[..., 1:-1]) / 32.0
    return gx.permute(0, 2, 3, 1), gy.permute(0, 2, 3, 1)


def _bilinear(table: torch.Tensor, p: torch.Tensor, W: int) -> torch.Tensor:
    """Sample a (B, H*W, C) table at float pixels p (B, N, 2) whose 4 neighbours exist.

    One gather for the four corners of ``floor(p)`` (weights ``(1-du)(1-dv)``, ``du(1-dv)``,
    ``(1-du)dv``, ``du dv``).
    """
    u, v = p[..., 0], p[..., 1]
    u0, v0 = torch.floor(u), torch.floor(v)
    du, dv = u - u0, v - v0
    i00 = (u0 + W * v0).long()
    idx = torch.stack((i00, i00 + 1, i00 + W, i00 + W + 1), 1)  # (B, 4, N)
    B, _, N = idx.shape
    C = table.shape[-1]
    vals = torch.gather(table, 1, idx.reshape(B, 4 * N, 1).expand(-1, -1, C)).view(B, 4, N, C)
    w = torch.stack(((1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv), 1)
    return (vals * w.unsqueeze(-1)).sum(1)


def iter_proj(
    rays1: torch.Tensor,
    targets: torch.Tensor,
    p_init: torch.Tensor,
    params: MatchingParams = MatchingParams(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point LM on the pixel coordinate (spec §5.2).

    Args:
        rays1: (B, H, W, 3) unit rays of image 1.
        targets: (B, N, 3) unit target rays.
        p_init: (B, N, 2) initial pixels (u, v).

    Returns:
        p (B, N, 2) final float pixels and converged (B, N) bool.
    """
    B, H, W, _ = rays1.shape
    gx, gy = _scharr_gradients(rays1)
    table = torch.cat((rays1, gx, gy), -1).reshape(B, H * W, 9)
    ray_table = rays1.reshape(B, H * W, 3)
    lo = torch.tensor([1.0, 1.0], dtype=p_init.dtype, device=p_init.device)
    hi = torch.tensor([W - 2.0, H - 2.0], dtype=p_init.dtype, device=p_init.device)
    p = torch.maximum(torch.minimum(p_init, hi), lo)
    lam = torch.full(p.shape[:-1], params.lambda_init, dtype=p.dtype, device=p.device)
    converged = torch.zeros(p.shape[:-1], dtype=torch.bool, device=p.device)
    for _ in range(params.max_iter):  # fixed count, no early exit (parity with upstream)
        s = _bilinear(table, p, W)
        r = s[..., :3]
        r = r / r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        jx, jy = s[..., 3:6], s[..., 6:9]
        e = r - targets
        cost = (e * e).sum(-1)
        a11 = (jx * jx).sum(-1) + lam
        a12 = (jx * jy).sum(-1)
        a22 = (jy * jy).sum(-1) + lam
        b1 = -(jx * e).sum(-1)
        b2 = -(jy * e).sum(-1)
        det = a11 * a22 - a12 * a12
        inv_det = 1.0 / torch.where(det.abs() < 1e-30, torch.full_like(det, 1e-30), det)
        du = (a22 * b1 - a12 * b2) * inv_det
        dv = (-a12 * b1 + a11 * b2) * inv_det
        p_new = torch.maximum(torch.minimum(p + torch.stack((du, dv), -1), hi), lo)
        r_new = _bilinear(ray_table, p_new, W)
        r_new = r_new / r_new.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        e_new = r_new - targets
        cost_new = (e_new * e_new).sum(-1)
        ok = cost_new < cost
        p = torch.where(ok.unsqueeze(-1), p_new, p)
        lam = torch.where(ok, lam * 0.1, lam * 10.0)
        converged = torch.where(
            ok, cost_new < params.convergence_thresh, cost < params.convergence_thresh
        )
    return p, converged


def refine_matches(
    D1: torch.Tensor,
    D2q: torch.Tensor,
    p_int: torch.Tensor,
    radius: int = 3,
    dilation_max: int = 5,
    chunk: int = 8192,
) -> torch.Tensor:
    """Descriptor refinement in a dilated window (spec §5.4).

    Args:
        D1: (B, H, W, d) descriptors of image 1.
        D2q: (B, N, d) descriptors of the queries.
        p_int: (B, N, 2) int64 integer start pixels (u, v).
        chunk: queries scored at once per level (bounds the (chunk, (2r+1)², d) gather).

    Returns:
        (B, N, 2) int64 refined pixels. Same result as the sequential scan of upstream: the
        candidates of a level are ordered column offset outer, row offset inner; the first maximum
        of a level replaces the best only when strictly greater; the best score is not reset
        between levels and starts at the smallest positive normal half (≈6.1e-5).
    """
    B, H, W, d = D1.shape
    N = p_int.shape[1]
    table = D1.reshape(B, H * W, d)
    off = torch.arange(-radius, radius + 1, device=D1.device)
    oa, ob = torch.meshgrid(off, off, indexing="ij")  # a (column) outer, b (row) inner
    oa, ob = oa.reshape(-1), ob.reshape(-1)
    best = torch.full((B, N), 6.103515625e-05, dtype=D1.dtype, device=D1.device)
    q = p_int.clone()
    neg = torch.tensor(float("-inf"), dtype=D1.dtype, device=D1.device)
    for dil in range(dilation_max, 0, -1):
        for s in range(0, N, chunk):
            c = q[:, s : s + chunk]  # (B, n, 2) centre of this level
            cu = c[..., :1] + dil * oa  # (B, n, K)
            cv = c[..., 1:] + dil * ob
            inside = (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H)
            lin = cu.clamp(0, W - 1) + W * cv.clamp(0, H - 1)
            n, K = lin.shape[1], lin.shape[2]
            cand = torch.gather(table, 1, lin.reshape(B, n * K, 1).expand(-1, -1, d))
            score = (cand.reshape(B, n, K, d) * D2q[:, s : s + chunk, None, :]).sum(-1)
            score = torch.where(inside, score, neg)
            top, arg = score.max(-1)  # first maximum in scan order
            better = top > best[:, s : s + chunk]
            best[:, s : s + chunk] = torch.where(better, top, best[:, s : s + chunk])
            new = torch.stack(
                (cu.gather(-1, arg[..., None])[..., 0], cv.gather(-1, arg[..., None])[..., 0]), -1
            )
            q[:, s : s + chunk] = torch.where(better[..., None], new, c)
    return q


def stride_queries(H: int, W: int, stride: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Linear indices (N,) of a regular pixel grid with the given stride (offset stride // 2)."""
    o = stride // 2
    v, u = torch.meshgrid(
        torch.arange(o, H, stride, device=device),
        torch.arange(o, W, stride, device=device),
        indexing="ij",
    )
    return (u + W * v).reshape(-1)


def match(
    X1: torch.Tensor,
    X2: torch.Tensor,
    D1: torch.Tensor,
    D2: torch.Tensor,
    *,
    idx_init: torch.Tensor | None = None,
    query_idx: torch.Tensor | None = None,
    params: MatchingParams = MatchingParams(),
) -> MatchResult:
    """Match image 2's pixels into image 1 (spec §5).

    Args:
        X1: (B, H, W, 3) reference pointmap in camera 1.
        X2: (B, H, W, 3) image 2's pointmap expressed in camera 1 (queries).
        D1, D2: (B, H, W, d) unit descriptors.
        idx_init: optional (B, Nq) warm-start linear indices into image 1.
        query_idx: optional (Nq,) linear indices of the queried pixels of image 2
            (default: all pixels).
        params: :class:`MatchingParams`; ``dist_thresh`` is in the pointmaps' units.

    Returns:
        :class:`MatchResult`.
    """
    B, H, W, _ = X1.shape
    dev = X1.device
    n = H * W
    if query_idx is None:
        query_idx = torch.arange(n, device=dev)
    query_idx = query_idx.to(dev)
    Nq = query_idx.numel()
    X1f = X1.reshape(B, n, 3).float()
    X2q = X2.reshape(B, n, 3).float()[:, query_idx]
    rays1 = X1.float() / X1.float().norm(dim=-1, keepdim=True).clamp_min(1e-12)
    targets = X2q / X2q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    init = query_idx.unsqueeze(0).expand(B, Nq) if idx_init is None else idx_init.to(dev)
    p0 = torch.stack(((init % W), torch.div(init, W, rounding_mode="floor")), -1).float()
    p, converged = iter_proj(rays1, targets, p0, params)
    p_int = torch.floor(p).long()
    lin = p_int[..., 0] + W * p_int[..., 1]
    X1m = torch.gather(X1f, 1, lin.unsqueeze(-1).expand(-1, -1, 3))
    valid = converged & ((X1m - X2q).norm(dim=-1) < params.dist_thresh)
    if params.radius > 0:
        D2q = D2.reshape(B, n, -1)[:, query_idx].to(D1.dtype)
        p_int = refine_matches(D1, D2q, p_int, params.radius, params.dilation_max)
        lin = p_int[..., 0] + W * p_int[..., 1]
    return MatchResult(idx=lin, valid=valid, query_idx=query_idx)
