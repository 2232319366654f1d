"""Projective data association: iterative projective matching + descriptor refinement.

Follows spec-mast3r-slam §5 in vectorized torch (one code path on CPU and CUDA). For every query
point ``X2_n`` (image 2's pixels expressed in camera 1) find the pixel of image 1 whose ray best
matches the query's ray, by a per-point Levenberg-Marquardt on the pixel coordinate (§5.2), check
3-D consistency (§5.3), then refine the match in a dilated window by descriptor correlation (§5.4).

Pixels: linear index ``m = u + W v``; integer coordinates are pixel centres.

Deviations from upstream, for CPU speed (see docs/fusion.md, "Speed"):

* the query set may be a subset of image 2's pixels (``query_idx``, e.g. a regular stride);
* the LM Jacobian is by default the derivative of the bilinear ray interpolant, taken from the
  four corners the step fetches anyway, so no full-resolution gradient image is built
  (``MatchingParams.jacobian = "scharr"`` keeps upstream's sampled Scharr gradients);
* converged points that stopped moving leave the LM loop early (``freeze_step``).

Per-point state is kept in (component, point) layout ((3, M) rays, (2, M) pixels): reductions
over the 3 components then run along contiguous memory, which is several times faster on a CPU
than reducing a trailing dimension of size 3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch


@dataclass(frozen=True)
class MatchingParams:
    """Parameters of :func:`match` (spec §5.5 defaults)."""

    max_iter: int = 10
    lambda_init: float = 1e-8
    convergence_thresh: float = 1e-6
    dist_thresh: float = 0.1
    radius: int = 3
    dilation_max: int = 5
    jacobian: Literal["bilinear", "scharr"] = "bilinear"
    """LM Jacobian: ``"scharr"`` samples the Scharr gradient image of the rays bilinearly
    (upstream); ``"bilinear"`` differentiates the bilinear ray interpolant itself from the
    four corners already fetched (same cost function and accept test, no full-resolution
    gradient image: about 3x cheaper on a CPU)."""
    freeze_step: float = 1e-3
    """Pixels: a converged point whose last LM step was smaller stops iterating (see ``_lm``);
    0 runs every point for all ``max_iter`` iterations (upstream)."""


@dataclass
class MatchResult:
    """Matches for the queries of image 2 into image 1 (batched)."""

    idx: torch.Tensor
    """(B, Nq) int64 linear pixel index into image 1."""
    valid: torch.Tensor
    """(B, Nq) bool: converged and 3-D consistent (decided before descriptor refinement)."""
    query_idx: torch.Tensor
    """(Nq,) int64 linear pixel index of each query in image 2."""


def _scharr_into(R: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> None:
    """Scharr/32 gradients of R (B, H, W, C) written into gx, gy (B, H, W, C) (views allowed).

    Equals the cross-correlation with ``[[-3, 0, 3], [-10, 0, 10], [-3, 0, 3]] / 32`` (and its
    transpose) after reflect-padding by one pixel, written as shifted differences without the
    padded copy: reflection makes the x-derivative 0 in the first and last column (and the
    y-derivative in the first and last row) and doubles the one existing neighbour row (column)
    of the smoothing there.
    """
    H, W = R.shape[1], R.shape[2]
    dx = R[:, :, 2:] - R[:, :, :-2]  # (B, H, W-2, C): central difference of columns 1..W-2
    ox = gx[:, :, 1:-1]
    torch.add(dx[:, :-2], dx[:, 2:], out=ox[:, 1:-1])
    torch.add(dx[:, 1:2], dx[:, 1:2], out=ox[:, :1])
    torch.add(dx[:, H - 2 : H - 1], dx[:, H - 2 : H - 1], out=ox[:, H - 1 :])
    ox.mul_(3.0).add_(dx, alpha=10.0).div_(32.0)
    gx[:, :, 0].zero_()
    gx[:, :, W - 1].zero_()
    dy = R[:, 2:] - R[:, :-2]  # (B, H-2, W, C): central difference of rows 1..H-2
    oy = gy[:, 1:-1]
    torch.add(dy[:, :, :-2], dy[:, :, 2:], out=oy[:, :, 1:-1])
    torch.add(dy[:, :, 1:2], dy[:, :, 1:2], out=oy[:, :, :1])
    torch.add(dy[:, :, W - 2 : W - 1], dy[:, :, W - 2 : W - 1], out=oy[:, :, W - 1 :])
    oy.mul_(3.0).add_(dy, alpha=10.0).div_(32.0)
    gy[:, 0].zero_()
    gy[:, H - 1].zero_()


def _scharr_gradients(R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scharr/32 x and y gradients of (B, H, W, C), reflect padding; returns two (B, H, W, C)."""
    gx, gy = torch.empty_like(R), torch.empty_like(R)
    _scharr_into(R, gx, gy)
    return gx, gy


def ray_planes(X: torch.Tensor) -> torch.Tensor:
    """Unit rays ``R = X / |X|`` of (B, H, W, 3) points as planes (3, B*H*W) float32 (§5.1)."""
    X = X.reshape(-1, 3).float()
    x, y, z = X.unbind(-1)
    inv = x * x
    inv.addcmul_(y, y).addcmul_(z, z).clamp_min_(1e-24).rsqrt_()
    out = torch.empty(3, X.shape[0], dtype=torch.float32, device=X.device)
    return torch.mul(X.T, inv, out=out)  # planes: contiguous per component


def ray_table(X: torch.Tensor) -> torch.Tensor:
    """The 9-channel image ``[R, G_x, G_y]`` of spec §5.1 as planes, (B, H, W, 3) -> (9, B*H*W).

    ``R = X / |X|`` (X need not be normalised) and its Scharr/32 gradients (reflect padding).
    """
    B, H, W, _ = X.shape
    T = torch.empty(9, B, H, W, dtype=torch.float32, device=X.device)
    T[:3] = ray_planes(X).view(3, B, H, W)
    Rl = T[:3].permute(1, 2, 3, 0)  # (B, H, W, 3) view
    _scharr_into(Rl, T[3:6].permute(1, 2, 3, 0), T[6:9].permute(1, 2, 3, 0))
    return T.view(9, B * H * W)


def _corners(
    planes: torch.Tensor, p: torch.Tensor, base: torch.Tensor, W: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The four neighbours of float pixels p (2, M) in (C, B*H*W) planes (they must exist).

    Returns corner values (C, 4, M) in the order ``(u0, v0), (u0+1, v0), (u0, v0+1),
    (u0+1, v0+1)`` (one ``index_select``) and the fractional offsets du, dv (M,).
    """
    f = torch.floor(p)
    w = p - f
    i00 = (f[0] + W * f[1]).long() + base
    idx = torch.stack((i00, i00 + 1, i00 + W, i00 + (W + 1)))  # (4, M)
    v = planes.index_select(1, idx.view(-1)).view(planes.shape[0], 4, -1)
    return v, w[0], w[1]


def _interp(v: torch.Tensor, du: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of corner values (C, 4, M) (order of :func:`_corners`) -> (C, M)."""
    top = torch.lerp(v[:, 0], v[:, 1], du)
    bot = torch.lerp(v[:, 2], v[:, 3], du)
    return torch.lerp(top, bot, dv)


def _unit_error(r: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Renormalised ray minus target and its squared norm; (3, M) -> (3, M), (M,)."""
    e = r * (r * r).sum(0).clamp_min_(1e-24).rsqrt_() - targets
    return e, (e * e).sum(0)


def _lm(
    X1: torch.Tensor,
    targets: torch.Tensor,
    p: torch.Tensor,
    base: torch.Tensor,
    params: MatchingParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The LM loop of spec §5.2 on flattened points in (component, point) layout.

    A point leaves the loop once it has converged and its last step moved it by less than
    ``params.freeze_step`` pixels (or was rejected): its later LM steps would only shrink
    (quadratic convergence, growing damping), so the loop runs on the still-moving points only
    and ends when none is left. Points that have not converged run all ``max_iter`` steps.

    Args:
        X1: (B, H, W, 3) reference points (their rays are the reference ray image).
        targets: (3, M) unit target rays; p: (2, M) initial pixels; base: (M,) ``b H W``.

    Returns:
        p (2, M) and converged (M,).
    """
    _, H, W, _ = X1.shape
    scharr = params.jacobian == "scharr"
    planes = ray_table(X1) if scharr else ray_planes(X1)
    rays = planes[:3]
    p = p.clone()
    p[0].clamp_(1.0, W - 2.0)
    p[1].clamp_(1.0, H - 2.0)
    M = p.shape[1]
    p_out = p
    conv_out = torch.zeros(M, dtype=torch.bool, device=p.device)
    lam = torch.full((M,), params.lambda_init, dtype=p.dtype, device=p.device)
    tiny = torch.tensor(1e-30, dtype=p.dtype, device=p.device)
    act: torch.Tensor | None = None  # global indices of the active points (None: all)
    t = targets
    for it in range(params.max_iter):
        v, du, dv = _corners(planes, p, base, W)
        if scharr:
            s = _interp(v, du, dv)
            r, jx, jy = s[:3], s[3:6], s[6:9]
        else:  # exact derivatives of the bilinear ray interpolant, from the same 4 corners
            d_top, d_bot = v[:, 1] - v[:, 0], v[:, 3] - v[:, 2]
            top = torch.addcmul(v[:, 0], du, d_top)
            jy = torch.addcmul(v[:, 2], du, d_bot).sub_(top)
            r = torch.addcmul(top, dv, jy)
            jx = torch.lerp(d_top, d_bot, dv)
        e, cost = _unit_error(r, t)
        a11 = (jx * jx).sum(0) + lam
        a12 = (jx * jy).sum(0)
        a22 = (jy * jy).sum(0) + lam
        b1 = (jx * e).sum(0)  # = −(Jᵀe)_1; the sign is folded into the step below
        b2 = (jy * e).sum(0)
        det = a11 * a22 - a12 * a12
        inv_det = torch.where(det.abs() < 1e-30, tiny, det).reciprocal_()
        p_new = torch.stack((a12 * b2 - a22 * b1, a12 * b1 - a11 * b2)).mul_(inv_det).add_(p)
        p_new[0].clamp_(1.0, W - 2.0)
        p_new[1].clamp_(1.0, H - 2.0)
        vn, dun, dvn = _corners(rays, p_new, base, W)
        _, cost_new = _unit_error(_interp(vn, dun, dvn), t)
        ok = cost_new < cost
        conv = torch.where(ok, cost_new, cost) < params.convergence_thresh
        moved = ok & ((p_new - p).abs().amax(0) >= params.freeze_step)
        p = torch.where(ok, p_new, p)
        lam = lam * torch.where(ok, 0.1, 10.0)
        if it == params.max_iter - 1:
            keep = None
        elif params.freeze_step <= 0:
            continue
        else:
            keep = ~conv | moved
            if bool(keep.all()):
                continue
        # write the leaving points back; continue with the others
        if act is None:
            p_out, conv_out = p, conv
            if keep is None:
                break
            act = torch.nonzero(keep)[:, 0]
        else:
            done = act if keep is None else act[~keep]
            sel = slice(None) if keep is None else ~keep
            p_out[:, done] = p[:, sel]
            conv_out[done] = conv[sel]
            if keep is None:
                break
            act = act[keep]
        if act.numel() == 0:
            break
        p, lam, t, base = p[:, keep], lam[keep], t[:, keep], base[keep]
    return p_out, conv_out


def iter_proj(
    rays1: torch.Tensor,
    targets: torch.Tensor,
    p_init: torch.Tensor,
    params: MatchingParams = MatchingParams(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point LM on the pixel coordinate (spec §5.2).

    Args:
        rays1: (B, H, W, 3) rays of image 1 (normalised here; a pointmap works too).
        targets: (B, N, 3) unit target rays.
        p_init: (B, N, 2) initial pixels (u, v).

    Returns:
        p (B, N, 2) final float pixels and converged (B, N) bool.
    """
    B, H, W, _ = rays1.shape
    N = targets.shape[1]
    base = _image_base(B, N, H * W, rays1.device)
    t = targets.reshape(B * N, 3).float().T
    p, conv = _lm(rays1, t, p_init.reshape(B * N, 2).float().T, base, params)
    return p.T.reshape(B, N, 2), conv.view(B, N)


def _image_base(B: int, N: int, n: int, device: torch.device | str) -> torch.Tensor:
    """(B*N,) row offset ``b n`` of each flattened point into a (B*n, C) table."""
    return (torch.arange(B, device=device) * n).repeat_interleave(N)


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
        chunk: queries scored at once per level (bounds the (chunk, (2r+1)², d) gather buffer).

    Returns:
        (B, N, 2) int64 refined pixels. Same result as the sequential scan of upstream: the
        candidates of a level are ordered column offset outer, row offset inner; the first maximum
        of a level replaces the best only when strictly greater; the best score is not reset
        between levels and starts at the smallest positive normal half (≈6.1e-5).
    """
    B, H, W, d = D1.shape
    N = p_int.shape[1]
    M = B * N
    dev = D1.device
    table = D1.reshape(B * H * W, d)
    D2f = D2q.reshape(M, 1, d).to(D1.dtype)
    base = _image_base(B, N, H * W, dev)
    off = torch.arange(-radius, radius + 1, device=dev)
    S = off.numel()
    K = S * S
    best = torch.full((M,), 6.103515625e-05, dtype=D1.dtype, device=dev)
    q = p_int.reshape(M, 2).clone()
    n_chunk = min(chunk, M)
    cand = torch.empty(n_chunk * K, d, dtype=D1.dtype, device=dev)  # reused gather buffer
    score = torch.empty(n_chunk, 1, K, dtype=D1.dtype, device=dev)
    for dil in range(dilation_max, 0, -1):
        for s in range(0, M, n_chunk):
            n = min(n_chunk, M - s)
            c = q[s : s + n]  # (n, 2) centre of this level
            # Candidates c + dil (a, b): separable in the column (a) and row (b) offsets, so the
            # index maths runs on (n, S) and one broadcast add gives the (n, S*S) grid, a outer.
            cu = c[:, :1] + dil * off  # (n, S)
            cv = c[:, 1:] + dil * off
            in_u, in_v = (cu >= 0) & (cu < W), (cv >= 0) & (cv < H)
            row = W * cv.clamp(0, H - 1) + base[s : s + n, None]
            lin = cu.clamp(0, W - 1).unsqueeze(-1) + row.unsqueeze(1)  # (n, S, S)
            cb, sc = cand[: n * K], score[:n, 0]
            torch.index_select(table, 0, lin.view(-1), out=cb)
            # (1, d) @ (d, K) per query: a much faster CPU path than (K, d) @ (d, 1)
            torch.bmm(D2f[s : s + n], cb.view(n, K, d).transpose(1, 2), out=sc.unsqueeze(1))
            outside = ~(in_u.unsqueeze(-1) & in_v.unsqueeze(1)).view(n, K)
            top, arg = sc.masked_fill_(outside, float("-inf")).max(-1)  # first maximum
            better = top > best[s : s + n]
            best[s : s + n] = torch.where(better, top, best[s : s + n])
            new = torch.stack((c[:, 0] + dil * off[arg // S], c[:, 1] + dil * off[arg % S]), -1)
            q[s : s + n] = torch.where(better[:, None], new, c)
    return q.view(B, N, 2)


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
    M = B * Nq
    X2q = X2.reshape(B, n, 3).index_select(1, query_idx).float().reshape(M, 3)
    targets = X2q.T * (X2q * X2q).sum(-1).clamp_min(1e-24).rsqrt()  # (3, M)
    init = query_idx.expand(B, Nq) if idx_init is None else idx_init.to(dev)
    init = init.reshape(M)
    p0 = torch.stack((init % W, torch.div(init, W, rounding_mode="floor"))).float()
    base = _image_base(B, Nq, n, dev)
    p, converged = _lm(X1, targets, p0, base, params)
    p_int = torch.floor(p).long().T  # (M, 2)
    lin = p_int[:, 0] + W * p_int[:, 1]
    X1m = X1.reshape(B * n, 3).index_select(0, lin + base).float()
    valid = converged & ((X1m - X2q).norm(dim=-1) < params.dist_thresh)
    if params.radius > 0:
        D2q = D2.reshape(B, n, -1).index_select(1, query_idx)
        p_int = refine_matches(D1, D2q, p_int.view(B, Nq, 2), params.radius, params.dilation_max)
        lin = (p_int[..., 0] + W * p_int[..., 1]).reshape(M)
    return MatchResult(idx=lin.view(B, Nq), valid=valid.view(B, Nq), query_idx=query_idx)
