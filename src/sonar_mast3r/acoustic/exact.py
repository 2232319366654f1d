"""``exact`` carving mode: every voxel whose centre lies in the sonar frustum counts once per
frame, looked up at its true range and azimuth (``docs/acoustic.md``).

Per batch of frames:

1. the stored images become polar (B, R, N) (bilinear from the cartesian fan image), are
   z-score thresholded (:mod:`sonar_mast3r.acoustic.preprocess`) and dilated to a voxel's
   footprint: a pixel of the lookup image is a return when any return lies within
   ``+-footprint * v / 2`` in range and ``+-footprint * v / (2 r)`` in azimuth, so the lookup
   matches the voxel size whatever it is (integral image, four gathers);
2. the grid is cut into cubic blocks; a conservative test of each block's centre against the
   frustum inflated by the block radius keeps the few blocks a frame can touch;
3. for every voxel of a kept block, its centre in the sonar frame ``s = R^T (c - t)`` is an
   affine function of the voxel index (one broadcast add per axis); the centre is in the
   frustum when ``r_min <= |s| < r_max``, ``|atan2(s_y, s_x)| <= fov / 2`` and
   ``|elevation| <= aperture / 2``; it then reads range bin ``floor(|s| / dr)`` and beam
   ``floor((azimuth + fov / 2) / dtheta)``;
4. ``obs`` and ``occ`` are accumulated per block with ``index_add_``.

Everything is float32 torch on the configured device (poses and block centres in float64).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sonar_mast3r.acoustic.geometry import cartesian_to_polar_maps
from sonar_mast3r.acoustic.preprocess import row_thresholds
from sonar_mast3r.io.sonar import SonarGeometry

#: Upper bound on voxels evaluated in one vectorized chunk (memory vs. per-op overhead).
CHUNK_VOXELS = 1 << 20


def block_size_for(shape: tuple[int, int, int], voxel_size: float) -> int:
    """Edge (voxels) of the culling blocks: about 15-20 cm, between 2 and 8 voxels."""
    return int(min(8, max(2, round(0.16 / voxel_size))))


def footprint_halfwidths(
    geometry: SonarGeometry, voxel_size: float, scale: float = 1.0
) -> tuple[int, np.ndarray]:
    """Half-widths of a voxel's image footprint: range bins (int) and beams per range bin
    (int64 (R,)), ``round(scale * v / 2 / dr)`` and ``round(scale * v / 2 / (r dtheta))``."""
    res = geometry.range_resolution
    dtheta = geometry.azimuth_fov / geometry.n_beams
    half = 0.5 * scale * voxel_size
    hr = round(half / res)
    r = np.maximum(geometry.ranges(), 0.5 * res)
    hb = np.minimum(np.round(half / (r * dtheta)), geometry.n_beams).astype(np.int64)
    return hr, hb


class ExactCarver:
    """Frustum-exact carving on a :class:`~sonar_mast3r.acoustic.carve.GridSpec`."""

    def __init__(self, config, geometry: SonarGeometry, spec, device: torch.device) -> None:
        self.config = config
        self.geometry = geometry
        self.spec = spec
        self.device = device
        dev = device
        g = geometry
        self.R, self.N = g.n_ranges, g.n_beams
        v = spec.voxel_size

        # polar conversion (cartesian datasets): nearest cartesian pixel of each bin centre
        if g.layout == "cartesian":
            h, w = g.cartesian_shape()
            mx, my = cartesian_to_polar_maps(g, dev)
            col, row = torch.round(mx).long(), torch.round(my).long()
            ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            self._polar_idx = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).reshape(-1)
            self._polar_ok = ok.reshape(-1)
        else:
            self._polar_idx = None

        # footprint: range half-width (bins) and, per range bin, azimuth half-width (beams);
        # beams are max-pooled in groups of ``sb`` (<= the narrowest half-width) first
        hr, hb = footprint_halfwidths(g, v, config.footprint_scale)
        sb = 1
        while sb * 2 <= max(1, int(hb.min())) and self.N % (sb * 2) == 0:
            sb *= 2
        self.hr, self.sb = hr, sb
        self.Nc = self.N // sb
        wb = np.floor(hb / sb + 0.5).astype(np.int64)
        c = np.arange(self.Nc)
        lo = np.clip(c[None, :] - wb[:, None], 0, self.Nc)
        hi = np.clip(c[None, :] + wb[:, None] + 1, 0, self.Nc)
        base = (np.arange(self.R) * (self.Nc + 1))[:, None]
        self._az_lo = torch.as_tensor((base + lo).reshape(-1), device=dev)
        self._az_hi = torch.as_tensor((base + hi).reshape(-1), device=dev)

        # frustum
        self.r_min = float(g.min_range)
        self.r_max = float(g.max_range)
        self.half_fov = g.azimuth_fov / 2
        self.half_ap = g.elevation_aperture / 2
        self.inv_dr = 1.0 / g.range_resolution
        self.inv_dtheta = g.n_beams / g.azimuth_fov

        # blocks
        k = block_size_for(spec.shape, v)
        self.k = k
        nb = tuple(-(-s // k) for s in spec.shape)
        self.nb = nb
        a, bb, c = np.meshgrid(*(np.arange(n) for n in nb), indexing="ij")
        first = np.stack([a, bb, c], -1).reshape(-1, 3) * k  # first voxel index of each block
        self._block_first = torch.as_tensor(spec.origin + (first + 0.5) * v, device=dev)
        self._block_centre = self._block_first + (k - 1) * v / 2
        self.block_radius = math.sqrt(3) * (k - 1) * v / 2
        ar = torch.arange(k, device=dev, dtype=torch.float32) * v
        self._ar = ar
        self.extra = {"block_size": k, "footprint_halfwidth_bins": self.hr, "beam_pool": self.sb}

    # ---------------------------------------------------------------------------------------
    def lookup_images(self, images: list[np.ndarray]) -> torch.Tensor:
        """Footprint-dilated return images, bool (B, R, N / sb) (beams pooled by ``sb``)."""
        dev = self.device
        x = torch.from_numpy(np.stack(images)).to(dev)
        bsz = x.shape[0]
        if self._polar_idx is not None:
            polar = x.reshape(bsz, -1).index_select(1, self._polar_idx) * self._polar_ok
            polar = polar.reshape(bsz, self.R, self.N)
        else:
            polar = x
        thr, gate = row_thresholds(polar, self.config.preprocess)
        # thresholds are per row, so beams can be max-pooled before thresholding
        pooled = polar.reshape(bsz, self.R, self.Nc, self.sb).amax(-1) if self.sb > 1 else polar
        if pooled.dtype == torch.uint8:
            t8 = torch.ceil(thr).clamp(0, 256)
            gate = gate & (t8 < 256)
            ret = pooled >= t8.clamp_max(255).to(torch.uint8)[:, :, None]
        else:
            ret = pooled >= thr[:, :, None]
        ret &= gate[:, :, None]
        ret = _dilate_rows(ret, self.hr)
        cs = torch.zeros((bsz, self.R, self.Nc + 1), dtype=torch.int16, device=dev)
        torch.cumsum(ret, 2, dtype=torch.int16, out=cs[:, :, 1:])
        flat = cs.reshape(bsz, -1)
        cnt = flat.index_select(1, self._az_hi) - flat.index_select(1, self._az_lo)
        return (cnt > 0).reshape(bsz, self.R, self.Nc)

    def _keep_blocks(self, Rw: torch.Tensor, tw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(frame, block) pairs whose block may intersect the frustum (conservative)."""
        s = (
            torch.einsum("nk,bkj->bnj", self._block_centre, Rw)
            - torch.einsum("bk,bkj->bj", tw, Rw)[:, None]
        )
        rho = self.block_radius
        d = s.norm(dim=-1)
        keep = (d - rho < self.r_max) & (d + rho >= self.r_min)
        if self.half_fov < math.pi / 2:
            ca, sa = math.cos(self.half_fov), math.sin(self.half_fov)
            keep &= (-sa * s[..., 0] + ca * s[..., 1] < rho) & (
                -sa * s[..., 0] - ca * s[..., 1] < rho
            )
        h = torch.sqrt(s[..., 0] ** 2 + s[..., 1] ** 2)
        el = torch.atan2(s[..., 2].abs(), h)
        ang = (el - self.half_ap).clamp(0, math.pi / 2)
        keep &= (d * torch.sin(ang) < rho) | (d < rho)
        return keep.nonzero(as_tuple=True)

    def run(self, images, poses: np.ndarray, *, progress: bool = False):
        """Carve frames; returns int32 obs, occ counts (X, Y, Z) on the device."""
        from sonar_mast3r.acoustic._progress import batches

        dev = self.device
        k = self.k
        nblocks = int(np.prod(self.nb))
        obs = torch.zeros((nblocks, k**3), dtype=torch.int32, device=dev)
        occ = torch.zeros((nblocks, k**3), dtype=torch.int32, device=dev)
        ar = self._ar
        tan_fov = math.tan(min(self.half_fov, math.pi / 2 - 1e-9))
        wide = self.half_fov >= math.pi / 2
        tan2_ap = math.tan(self.half_ap) ** 2
        rmin2, rmax2 = self.r_min**2, self.r_max**2
        R_, N_ = self.R, self.Nc
        inv_dcol = self.inv_dtheta / self.sb
        for sl in batches(len(images), self.config.batch_frames, progress, "exact carving"):
            table = self.lookup_images(images[sl]).reshape(-1)
            T = torch.as_tensor(poses[sl], device=dev)
            Rw, tw = T[:, :3, :3], T[:, :3, 3]
            fr, blk = self._keep_blocks(Rw, tw)
            if fr.numel() == 0:
                continue
            # sonar-frame centre of each kept block's first voxel and the per-axis steps
            s0 = torch.einsum("nk,nkj->nj", self._block_first[blk] - tw[fr], Rw[fr]).float()
            ax = Rw[fr].float()  # row i = sonar coords of a unit step along world axis i
            per_chunk = max(1, CHUNK_VOXELS // k**3)
            for c0 in range(0, fr.numel(), per_chunk):
                c1 = min(c0 + per_chunk, fr.numel())
                f_c, b_c = fr[c0:c1], blk[c0:c1]
                s0c, axc = s0[c0:c1], ax[c0:c1]
                comp = []
                for j in range(3):  # s_j = s0_j + a*e_aj + b*e_bj + c*e_cj (broadcast)
                    sj = (s0c[:, j, None] + ar * axc[:, 0, j, None])[:, :, None, None]
                    sj = sj + (ar * axc[:, 1, j, None])[:, None, :, None]
                    sj = sj + (ar * axc[:, 2, j, None])[:, None, None, :]
                    comp.append(sj.reshape(c1 - c0, -1))
                sx, sy, sz = comp
                h2 = sx * sx + sy * sy
                r2 = h2 + sz * sz
                inside = (r2 >= rmin2) & (r2 < rmax2) & (sz * sz <= tan2_ap * h2)
                if wide:
                    inside &= torch.atan2(sy, sx).abs() <= self.half_fov
                else:
                    inside &= sy.abs() <= tan_fov * sx
                p = (torch.sqrt(r2) * self.inv_dr).to(torch.int64).clamp_(0, R_ - 1)
                bb = ((torch.atan2(sy, sx) + self.half_fov) * inv_dcol).to(torch.int64)
                bb = bb.clamp_(0, N_ - 1)
                idx = (f_c[:, None] * R_ + p) * N_ + bb
                hit = table[idx] & inside
                obs.index_add_(0, b_c, inside.to(torch.int32))
                occ.index_add_(0, b_c, hit.to(torch.int32))
        return self._unblock(obs), self._unblock(occ)

    def _unblock(self, counts: torch.Tensor) -> torch.Tensor:
        """Blocked (n_blocks, k^3) counts -> dense (X, Y, Z)."""
        k = self.k
        nx, ny, nz = self.nb
        dense = counts.reshape(nx, ny, nz, k, k, k).permute(0, 3, 1, 4, 2, 5)
        dense = dense.reshape(nx * k, ny * k, nz * k)
        X, Y, Z = self.spec.shape
        return dense[:X, :Y, :Z].contiguous()


def _dilate_rows(y: torch.Tensor, h: int) -> torch.Tensor:
    """Sliding OR over rows ``[i - h, i + h]`` of a bool (B, R, C) tensor (zeros outside),
    by doubling spans: O(log h) shifted ORs."""
    if h <= 0:
        return y
    b, n, c = y.shape
    w = 2 * h + 1
    pad = torch.zeros((b, h, c), dtype=y.dtype, device=y.device)
    m = torch.cat((pad, y, pad), 1)
    span = 1
    while span * 2 <= w:
        m = m[:, :-span] | m[:, span:]
        span *= 2
    return m[:, :n] | m[:, w - span : w - span + n]
