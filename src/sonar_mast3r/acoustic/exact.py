"""``exact`` carving mode: every voxel whose centre lies in the sonar frustum counts once per
frame, looked up at its true range and azimuth (``docs/acoustic.md``).

Per batch of frames:

1. the stored images become polar (nearest cartesian pixel of each bin centre), are z-score
   thresholded (:mod:`sonar_mast3r.acoustic.preprocess`, from one-pass row statistics) and
   dilated to a voxel's footprint: a pixel of the lookup image is a return when any return
   lies within ``+-footprint * v / 2`` in range and ``+-footprint * v / (2 r)`` in azimuth,
   so the lookup matches the voxel size whatever it is. This runs host-side in numpy /
   OpenCV over the whole batch: the thresholded flags are packed 8 frames to a byte (bit
   ``f % 8`` of byte ``[r, f // 8, c]``, range-major), so every OR of the dilation (by
   doubling spans per run of rows sharing a width) covers 8 frames;
2. the grid is cut into cubic blocks; a conservative test of each block's bounding ball
   against the frustum keeps the few blocks a frame can touch; blocks entirely inside skip
   the per-voxel tests of step 3, and straddling blocks of even edge >= 4 are split into 8
   sub-blocks tested the same way. The kept (frame, block) pairs come grouped, straddling
   ones first, so that each kind is processed as contiguous slices;
3. for every voxel of a kept (sub-)block, its centre in the sonar frame ``s = R^T (c - t)`` is
   an affine function of the voxel index (one broadcast add per axis); the centre is in the
   frustum when ``r_min <= |s| < r_max``, ``|atan2(s_y, s_x)| <= fov / 2`` and
   ``|elevation| <= aperture / 2``; it then reads its frame's bit at range bin
   ``floor(|s| / dr)`` and beam ``floor((azimuth + fov / 2) / dtheta)`` (voxels outside
   read a clamped entry and are masked off);
4. ``occ`` and the voxels a kept sub-block's frame missed are accumulated per block with
   ``index_add_``; ``obs`` = frames that kept the sub-block - missed.

Voxel arithmetic is float32 torch on the configured device (poses and block centres in
float64). The counts are reproducible to the bit: the lattice arithmetic is fixed, and each
chunk of step 3 holds the same voxels in the same order whatever the grouping (torch's
vectorized atan2 rounds the last few elements of a tensor differently from the others).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sonar_mast3r.acoustic.geometry import cartesian_to_polar_maps
from sonar_mast3r.acoustic.preprocess import thresholds_from_row_stats
from sonar_mast3r.io.sonar import SonarGeometry

#: Upper bound on voxels evaluated in one vectorized chunk (memory vs. per-op overhead).
CHUNK_VOXELS = 1 << 19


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
        _require_uniform_tables(g)

        # polar conversion (cartesian datasets): nearest cartesian pixel of each bin centre,
        # gathered on the host while the frames are stacked (numpy's take is the fastest gather)
        if g.layout == "cartesian":
            h, w = g.cartesian_shape()
            mx, my = (m.cpu().numpy() for m in cartesian_to_polar_maps(g))
            col, row = np.round(mx).astype(np.int64), np.round(my).astype(np.int64)
            ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            # pixels outside the fan read a zero appended after the image
            idx = np.where(ok, row.clip(0, h - 1) * w + col.clip(0, w - 1), h * w)
            self._polar_idx = idx.reshape(-1)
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
        # rows sharing a half-width form runs (it shrinks with range); rows nearer than the
        # minimum range are never looked up (one row of slack for the float32 floor) and
        # need no azimuth dilation
        wb = np.minimum(wb, self.Nc)
        first = min(max(0, math.floor(g.min_range / g.range_resolution) - 1), self.R - 1)
        edges = np.flatnonzero(np.diff(wb[first:])) + 1 + first
        starts = np.concatenate(([first], edges))
        stops = np.concatenate((edges, [self.R]))
        self._runs = [(int(a), int(b), int(wb[a])) for a, b in zip(starts, stops, strict=True)]
        self._first_row = first
        self._wmax = int(wb[first:].max())
        self._work: dict = {}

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
        self._origin64 = torch.as_tensor(np.asarray(spec.origin, dtype=np.float64), device=dev)
        self._block_centre32 = (self._block_centre - self._origin64).T.float().contiguous()
        ar = torch.arange(k, device=dev, dtype=torch.float32) * v
        # sub-blocks: blocks of even edge >= 4 split into 8 octants of edge h = k / 2; each
        # octant's lattice offsets are slices of the block's (same float32 values)
        self.h = k // 2 if k >= 4 and k % 2 == 0 else k
        m = k // self.h
        self.n_sub = m**3
        octs = [(i, j, q) for i in range(m) for j in range(m) for q in range(m)]
        self._octs = octs
        self._sub_ar = [tuple(ar[o * self.h : (o + 1) * self.h] for o in oct_) for oct_ in octs]
        self._sub_offset = torch.tensor(
            [[(o * self.h + (self.h - 1) / 2) * v for o in oct_] for oct_ in octs],
            dtype=torch.float32,
            device=dev,
        )
        self.sub_radius = math.sqrt(3) * (self.h - 1) * v / 2
        self.extra = {"block_size": k, "footprint_halfwidth_bins": self.hr, "beam_pool": self.sb}

    # ---------------------------------------------------------------------------------------
    def _workspace(self, bsz: int, dtype) -> dict:
        """Host buffers of a batch size, reused across batches (fresh large arrays would
        cost a page fault per 4 KiB on every batch)."""
        key = (bsz, np.dtype(dtype).str)
        ws = self._work.get(key)
        if ws is None:
            R, N, nc, W, hr = self.R, self.N, self.Nc, self._wmax, self.hr
            n_px = self.geometry.cartesian_shape() if self._polar_idx is not None else (0, 0)
            nb = -(-bsz // 8)  # bytes of packed frame bits per pixel
            words = -(-(R * nc) // 8)  # a frame's flags padded to whole uint64 words
            ws = {
                "stack": np.zeros((bsz, n_px[0] * n_px[1] + 1), dtype=dtype),
                "by_pixel": np.empty((R * N, bsz), dtype=dtype),
                "polar": np.empty((bsz * R, N), dtype=dtype),
                "sq": np.empty((bsz * R, N), dtype=np.uint16 if dtype == np.uint8 else dtype),
                # 0/1 return flags per frame; frames past bsz (up to 8 * nb) stay 0
                "flags": np.zeros((8 * nb, 8 * words), dtype=np.bool_),
                "packed": np.empty((nb, words), dtype=np.uint64),
                # range-major packed returns with W zero beams on both sides, two work arrays
                "ret": np.zeros((R + 2 * hr, nb, nc + 2 * W), dtype=np.uint8),
                "lev": np.zeros((2, (R + 2 * hr) * nb, nc + 2 * W), dtype=np.uint8),
                "out": np.zeros(R * nb * nc, dtype=np.uint8),
            }
            self._work = {key: ws}  # one batch size at a time (the last batch may be short)
        return ws

    def lookup_images(self, images: list[np.ndarray]) -> torch.Tensor:
        """Footprint-dilated return images, frames packed into bits: flat uint8 (R * nb *
        N / sb,), i.e. (R, nb, N / sb) with nb = ceil(B / 8) (beams pooled by ``sb``), where
        bit ``f % 8`` of byte ``[r, f // 8, c]`` is frame f's return flag.

        Host side in C-speed numpy / OpenCV calls, each over the whole batch: the polar
        gather runs on the frames-innermost transpose of the batch (one index lookup moves
        every frame's pixel); row statistics are single row reductions; the thresholded
        flags are packed 8 frames to a byte (by uint64 shifts and ORs), and the packed
        output is range-major, so that each run of rows sharing an azimuth width is one
        block, dilated by doubling spans (O(log w) ORs per pixel, each OR covering 8 frames).
        """
        import cv2

        bsz, R, N, nc, W = len(images), self.R, self.N, self.Nc, self._wmax
        dtype = np.uint8 if images[0].dtype == np.uint8 else np.float32
        ws = self._workspace(bsz, dtype)
        polar = ws["polar"]
        if self._polar_idx is not None:
            stack = ws["stack"]  # the last column stays 0: bins outside the image read it
            for k, img in enumerate(images):
                stack[k, :-1] = img.reshape(-1)
            by_pixel = ws["by_pixel"]
            np.take(cv2.transpose(stack), self._polar_idx, axis=0, out=by_pixel, mode="clip")
            cv2.transpose(by_pixel, dst=polar.reshape(bsz, R * N))
        else:
            for k, img in enumerate(images):
                polar[k * R : (k + 1) * R] = img
        # per-row sums, sums of squares and maxima (exact; squares as row_thresholds rounds
        # its norm**2)
        sq = ws["sq"]
        if dtype == np.uint8:
            s1 = cv2.reduce(polar, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).astype(np.float64)
            np.square(polar, dtype=np.uint16, out=sq)  # widening square: one pass
            # float32 sums of integers are exact while the total stays below 2^24
            s2 = cv2.reduce(sq, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32F).astype(np.float64)
            big = np.flatnonzero(s2 >= 2**24)
            if big.size:
                s2[big] = sq[big].sum(1, dtype=np.int64)
        else:
            s1 = polar.sum(1, dtype=np.float64)
            s2 = np.einsum("ij,ij->i", polar, polar, dtype=np.float64)
        row_max = torch.from_numpy(polar.reshape(bsz, R, N)).amax(2).float()
        row_sq = torch.from_numpy(np.sqrt(s2).reshape(bsz, R)).float().square()
        row_sum = torch.from_numpy(s1.reshape(bsz, R)).float()
        thr, gate = thresholds_from_row_stats(row_sum, row_sq, row_max, N, self.config.preprocess)
        # thresholds are per row, so beams can be max-pooled before thresholding
        pooled = polar
        step = 1
        while step < self.sb:
            pooled = np.maximum(pooled[:, 0::2], pooled[:, 1::2])
            step *= 2
        flags = ws["flags"]
        dst = flags[:bsz, : R * nc].reshape(bsz, R, nc)
        src = pooled.reshape(bsz, R, nc)
        if dtype == np.uint8:
            # value >= thr  <=>  value > ceil(thr) - 1; rows gated out get 255 (never exceeded)
            t8 = torch.ceil(thr).clamp(1, 256) - 1
            t8 = torch.where(gate, t8, 255.0).to(torch.uint8).numpy()
            np.greater(src, t8[:, :, None], out=dst)
        else:
            t = torch.where(gate, thr, float("inf")).numpy()
            np.greater_equal(src, t[:, :, None], out=dst)
        # frames -> bits: a uint64 word holds the 0/1 flags of 8 beams of one frame, so
        # shifting frame 8g + j's words by j stays inside each byte, and OR-ing the 8 frames
        # gives bytes whose bit j is frame 8g + j
        packed = ws["packed"]
        nb = packed.shape[0]
        words = flags.view(np.uint64).reshape(nb, 8, -1)
        np.copyto(packed, words[:, 0])
        for j in range(1, 8):
            np.left_shift(words[:, j], j, out=words[:, j])
            np.bitwise_or(packed, words[:, j], out=packed)
        # range-major (R, nb, nc), with hr zero rows before and after and W zero beams on
        # each side
        hr = self.hr
        ret = ws["ret"]
        ret[hr : hr + R, :, W : W + nc] = (
            packed.view(np.uint8)[:, : R * nc].reshape(nb, R, nc).transpose(1, 0, 2)
        )
        lev = ws["lev"]
        ncp = nc + 2 * W
        cur, span, parity = ret.reshape(-1, nb * ncp), 1, 0
        if hr > 0:  # range dilation over +-hr rows of the same frame, by doubling spans
            n = 2 * hr + 1
            while 2 * span <= n:
                nxt = lev[parity].reshape(-1, nb * ncp)
                np.bitwise_or(cur[:-span], cur[span:], out=nxt[:-span])
                cur, span, parity = nxt, 2 * span, 1 - parity
            nxt = lev[parity].reshape(-1, nb * ncp)
            np.bitwise_or(cur[:R], cur[n - span : n - span + R], out=nxt[:R])
            cur, parity = nxt, 1 - parity
        # azimuth dilation per run of rows sharing a half-width w, by doubling spans: level s
        # holds the OR over s beams, and a window of n = 2w + 1 beams is the OR of two
        # level-s entries (s the largest power of two <= n). Runs go from far (narrow) to
        # near (wide), so each new level is only built over the rows still to come.
        out_flat = ws["out"]
        out = out_flat.reshape(R * nb, nc)
        cur, span = cur.reshape(-1, ncp)[: R * nb], 1
        first = self._first_row * nb
        for a, b, w in reversed(self._runs):
            n = 2 * w + 1
            while 2 * span <= n:
                nxt = lev[parity]
                rows = slice(first, b * nb)
                np.bitwise_or(cur[rows, :-span], cur[rows, span:], out=nxt[rows, :-span])
                cur, span, parity = nxt, 2 * span, 1 - parity
            lo = W - w
            blk = slice(a * nb, b * nb)
            np.bitwise_or(
                cur[blk, lo : lo + nc], cur[blk, lo + n - span : lo + n - span + nc], out=out[blk]
            )
        return torch.from_numpy(out_flat).to(self.device)

    def _classify(self, sx, sy, sz, radius: float):
        """Conservative frustum test of balls (sonar-frame centres, float32, any shape):
        (may intersect, lies entirely inside).

        Every test is a signed distance compared with the radius plus 0.1 mm (far above the
        float32 error), so "may intersect" is a superset and "inside" a subset of the
        exact answer.
        """
        rho = radius + 1e-4
        h = torch.hypot(sx, sy)
        d = torch.hypot(h, sz)
        keep = (d < self.r_max + rho) & (d >= self.r_min - rho)
        ca, sa = math.cos(self.half_ap), math.sin(self.half_ap)
        el_dist = sz.abs() * ca - h * sa  # signed distance to the elevation cone (> 0 outside)
        keep &= el_dist < rho
        full = (d < self.r_max - rho) & (d > self.r_min + rho) & (el_dist < -rho)
        if self.half_fov < math.pi / 2:
            ca, sa = math.cos(self.half_fov), math.sin(self.half_fov)
            # larger signed distance to the two azimuth planes through the sonar (> 0
            # outside): max(ca sy - sa sx, -ca sy - sa sx) = |ca sy| - sa sx, also in float
            # (negation is exact and rounding monotone)
            az = (ca * sy).abs_().sub_(sa * sx)
            keep &= az < rho
            full &= az < -rho
        else:
            full &= False
        return keep, full

    def _keep_blocks(self, Rw: torch.Tensor, tw: torch.Tensor):
        """(frame, block) pairs whose block may intersect the frustum: those straddling its
        boundary first, then those lying entirely inside it, and the number of the former
        (:meth:`_classify` of the blocks' bounding balls, from float32 (B, 3, n_blocks)
        centres relative to the grid origin). Grouped by kind, the pairs of each kind are
        processed as contiguous slices (the counts do not depend on the pairs' order)."""
        o = self._origin64
        # s = R^T (c - t): (B, 3, n) = (B, 3, 3) @ (3, n) - (B, 3, 1)
        t32 = torch.einsum("bkj,bk->bj", Rw, tw - o).float()
        s = torch.matmul(Rw.float().transpose(1, 2), self._block_centre32)
        s.sub_(t32[:, :, None])
        keep, full = self._classify(*s.unbind(1), self.block_radius)
        fp, bp = (keep & ~full).nonzero(as_tuple=True)  # "inside" implies "may intersect"
        ff, bf = full.nonzero(as_tuple=True)
        return torch.cat((fp, ff)), torch.cat((bp, bf)), fp.numel()

    def run(self, images, poses: np.ndarray, *, progress: bool = False):
        """Carve frames; returns int32 obs, occ counts (X, Y, Z) on the device.

        Blocks of even edge k >= 4 are cut into 8 sub-blocks of edge h = k / 2 when they
        straddle the frustum's boundary: sub-blocks entirely inside skip the per-voxel
        tests, sub-blocks entirely outside are skipped. Counts are (k, k, k, n_blocks) (an
        octant is a strided view); ``seen`` is per octant.
        """
        from sonar_mast3r.acoustic._progress import batches

        dev = self.device
        h, n_sub = self.h, self.n_sub
        nblocks = int(np.prod(self.nb))
        # obs = (frames whose frustum may touch the sub-block) - (of those, frames that
        # missed the voxel); uint8 partial counts over < 256 frames, flushed to int32
        seen = torch.zeros((n_sub, nblocks), dtype=torch.int32, device=dev)
        k = self.k
        missed = torch.zeros((k, k, k, nblocks), dtype=torch.int32, device=dev)
        occ = torch.zeros((k, k, k, nblocks), dtype=torch.int32, device=dev)
        missed8 = torch.zeros((k, k, k, nblocks), dtype=torch.uint8, device=dev)
        occ8 = torch.zeros((k, k, k, nblocks), dtype=torch.uint8, device=dev)
        # uint8 batch counts (< 256 frames) and float32-exact table indices (< 2^24)
        batch = max(1, min(self.config.batch_frames, 255, ((1 << 24) - 2) // (self.R * self.Nc)))
        per_chunk = max(1, CHUNK_VOXELS // h**3)
        pending = 0  # frames counted in the uint8 arrays since they were last flushed
        for sl in batches(len(images), batch, progress, "exact carving"):
            if pending + (sl.stop - sl.start) > 255:  # flush before a uint8 count can overflow
                missed += missed8
                occ += occ8
                missed8.zero_()
                occ8.zero_()
                pending = 0
            pending += sl.stop - sl.start
            table = self.lookup_images(images[sl])  # flat (R, nb, Nc) packed frame bits
            T = torch.as_tensor(poses[sl], device=dev)
            Rw, tw = T[:, :3, :3], T[:, :3, 3]
            fr, blk, n_part = self._keep_blocks(Rw, tw)  # pairs [0, n_part) straddle
            n_pairs = fr.numel()
            if n_pairs == 0:
                continue
            # sonar-frame centre of each kept block's first voxel, s0_j = sum_i d_i R_ij in
            # float64 (summed left to right), and the per-axis steps (row i of ax = sonar
            # coords of a unit step along world axis i)
            d = self._block_first.index_select(0, blk) - tw.index_select(0, fr)
            Rk = Rw.reshape(-1, 9).index_select(0, fr)
            s0 = d[:, 0:1] * Rk[:, 0:3]
            s0 += d[:, 1:2] * Rk[:, 3:6]
            s0 += d[:, 2:3] * Rk[:, 6:9]
            s0 = s0.float()
            ax = Rw.float().reshape(-1, 9).index_select(0, fr).view(-1, 3, 3)
            inside = slice(n_part, n_pairs)
            # per octant: the pairs whose voxels are tested (1) and those inside (2), as
            # slices of the pairs or index tensors
            groups = [{1: [slice(0, n_part)], 2: [inside]}]
            ones = torch.ones((), dtype=torch.int32, device=dev)
            if n_sub > 1:
                # straddling blocks' sub-block centres: first voxel + (octant * h + (h - 1) /
                # 2) voxels per axis; 0 skip, 1 test every voxel, 2 inside
                part = slice(0, n_part)
                c = s0[part, None, :] + torch.einsum(
                    "tj,kjd->ktd", self._sub_offset, ax[part]
                )  # (n_part, 8, 3)
                kp, fp = self._classify(c[..., 0], c[..., 1], c[..., 2], self.sub_radius)
                cls = torch.where(fp, 2, torch.where(kp, 1, 0)).to(torch.uint8)
                seen.index_add_(1, blk[part], (cls > 0).T.to(torch.int32))
                seen.index_add_(1, blk[inside], ones.expand(n_sub, n_pairs - n_part))
                # an octant's inside pairs (straddling or not) stay in frame-major order: the
                # chunks hold the same voxels in the same places as they always did, since
                # torch's vectorized atan2 rounds a tensor's last few elements differently
                by_frame = torch.argsort(fr * nblocks + blk)
                is_in = torch.ones((n_pairs, n_sub), dtype=torch.bool, device=dev)
                is_in[part] = cls == 2
                is_in = is_in[by_frame]
                groups = [
                    {
                        1: [(cls[:, t] == 1).nonzero(as_tuple=True)[0]],
                        2: [by_frame[is_in[:, t].nonzero(as_tuple=True)[0]]],
                    }
                    for t in range(n_sub)
                ]
            else:
                seen.index_add_(1, blk, ones.expand(1, n_pairs))
            # a frame's returns are bit fr % 8 of the bytes at column offset (fr // 8) * Nc
            fbase = (torch.div(fr, 8, rounding_mode="floor") * self.Nc).to(torch.float32)
            fbit = (fr % 8).to(torch.uint8)
            row_stride = float(-(-(sl.stop - sl.start) // 8) * self.Nc)
            for t, (i, j, q) in enumerate(self._octs):
                offs = self._sub_ar[t]
                # the octant's voxels of every block: a strided (h, h, h, n_blocks) view
                oct_ = (
                    slice(i * h, (i + 1) * h),
                    slice(j * h, (j + 1) * h),
                    slice(q * h, (q + 1) * h),
                )
                missed_t, occ_t = missed8[oct_], occ8[oct_]
                for kind, sels in groups[t].items():
                    for ix in _pieces(sels, per_chunk):
                        outside, hit = self._chunk(
                            s0[ix],
                            ax[ix],
                            fbase[ix],
                            fbit[ix],
                            table,
                            row_stride,
                            offs,
                            tests=kind == 1,
                        )
                        if outside is not None:
                            missed_t.index_add_(3, blk[ix], outside.view(h, h, h, -1))
                        occ_t.index_add_(3, blk[ix], hit.view(h, h, h, -1))
        missed += missed8
        occ += occ8
        m = k // h
        seen = seen.view(m, 1, m, 1, m, 1, nblocks).expand(m, h, m, h, m, h, nblocks)
        obs = seen.reshape(k, k, k, nblocks) - missed
        return self._unblock(obs), self._unblock(occ)

    def _chunk(self, s0c, axc, fbase, fbit, table, row_stride: float, offs, tests: bool = True):
        """Frustum test and lookup for the voxels of a (sub-)block lattice of K kept blocks:
        uint8 (h^3, K) flags of voxels outside the frustum (None for lattices known to be
        inside) and of hits. ``offs``: the lattice's voxel offsets (metres) per world axis.

        Voxel-major (h, h, h, K) float32 arithmetic, in place where possible: the long
        innermost axis keeps every op vectorized.
        """
        oa, ob, oc = (o[:, None] for o in offs)
        K = s0c.shape[0]
        n = oa.shape[0] * ob.shape[0] * oc.shape[0]
        comp = []
        for j in range(3):  # s_j = s0_j + a*e_aj + b*e_bj + c*e_cj (broadcast, left to right)
            sj = (s0c[None, :, j] + oa * axc[None, :, 0, j])[:, None, :]
            sj = (sj + ob * axc[None, :, 1, j])[:, :, None, :]
            sj = sj + oc * axc[None, :, 2, j]
            comp.append(sj.reshape(n, K))
        sx, sy, sz = comp
        h2 = sx * sx
        h2.addcmul_(sy, sy)
        r2 = torch.addcmul(h2, sz, sz)
        t1 = torch.empty_like(sx)
        n_rows, n_cols = self.R, self.Nc
        if tests:  # the negation of: r_min <= r < r_max, |azimuth|, |elevation| in the fan
            outside = r2 >= self.r_max**2
            outside |= r2 < self.r_min**2
            if self.half_fov >= math.pi / 2:
                torch.atan2(sy, sx, out=t1)
                outside |= t1.abs_() > self.half_fov
            else:
                torch.abs(sy, out=t1)
                outside |= t1 > sx * math.tan(self.half_fov)
            torch.mul(sz, sz, out=t1)
            h2.mul_(math.tan(self.half_ap) ** 2)
            outside |= t1 > h2
        # table index (integers, exact in float32 below 2^24): (row * nb + frame // 8) * N +
        # column, then bit frame % 8 of that byte
        r2.sqrt_().mul_(self.inv_dr).floor_()
        torch.atan2(sy, sx, out=t1)
        t1.add_(self.half_fov).mul_(self.inv_dtheta / self.sb).floor_()
        if tests:  # a voxel of a full block lies inside: its row and column are in range
            r2.clamp_(max=n_rows - 1)
            t1.clamp_(0, n_cols - 1)
        t1.add_(r2, alpha=row_stride).add_(fbase)
        hit = table.index_select(0, t1.to(torch.int32).reshape(-1)).reshape(n, K)
        hit.bitwise_right_shift_(fbit)
        if not tests:
            return None, hit.bitwise_and_(1)
        # voxels outside read a clamped (valid) entry and are masked off (an AND of uint8
        # flags is far cheaper than a masked_fill_ of the indices)
        hit.bitwise_and_(outside.logical_not().view(torch.uint8))
        return outside.view(torch.uint8), hit

    def _unblock(self, counts: torch.Tensor) -> torch.Tensor:
        """Blocked (k, k, k, n_blocks) counts -> dense (X, Y, Z)."""
        k = self.k
        nx, ny, nz = self.nb
        dense = counts.reshape(k, k, k, nx, ny, nz).permute(3, 0, 4, 1, 5, 2)
        dense = dense.reshape(nx * k, ny * k, nz * k)
        X, Y, Z = self.spec.shape
        return dense[:X, :Y, :Z].contiguous()


def _pieces(sels: list, size: int):
    """Row selections of at most ``size`` rows each from ``sels`` (slices stay slices, i.e.
    views; index tensors are split)."""
    for sel in sels:
        if isinstance(sel, slice):
            for a in range(sel.start, sel.stop, size):
                yield slice(a, min(a + size, sel.stop))
        else:
            for a in range(0, sel.numel(), size):
                yield sel[a : a + size]


def _require_uniform_tables(g: SonarGeometry) -> None:
    """The lookup assumes evenly spaced beams and range bins (the geometry's defaults)."""
    from sonar_mast3r.errors import ConfigError

    b = np.arange(g.n_beams)
    beams = (b + 0.5) * g.azimuth_fov / g.n_beams - g.azimuth_fov / 2
    ranges = (np.arange(g.n_ranges) + 0.5) * g.range_resolution
    dth = g.azimuth_fov / g.n_beams
    if (
        np.abs(g.beam_angles() - beams).max() > 0.05 * dth
        or np.abs(g.ranges() - ranges).max() > 0.05 * g.range_resolution
    ):
        raise ConfigError(
            "exact carving needs evenly spaced beams and range bins (beam centres at "
            "(b + 0.5) * fov / n - fov / 2, bins at (p + 0.5) * max_range / n_ranges); this "
            "sonar's beam_angles_table / ranges_table differ"
        )
