"""Depth images rendered from an occupancy grid: the paper's ``D_A = F_D(K_i, T_Wf, V)``.

Each pixel's ray (camera model's own ``rays()``, unit directions, OpenCV camera frame) is
sampled at ``t_k = k * v`` (``v`` = voxel size, ``k >= 1``) from the camera centre; the depth is
the ``t_k`` of the first sample inside an occupied voxel (paper Sec. III-B). Depth is the
**distance along the ray** (the convention of ``D_O = ||X_ii||``); ``z_depth=True`` gives the
z coordinate in the camera frame instead. NaN marks pixels whose ray hits nothing within
``max_range``. ``subvoxel=True`` replaces ``t_k`` by the first point between the last free
and the first occupied sample that lies in an occupied voxel (the exact crossing of the voxel
surface).

The result equals brute-force sampling of every ``t_k``, but runs in a few vectorized
iterations: a distance transform of the free space says, per voxel, how many samples may be
skipped without passing any occupied voxel (empty-space skipping on the same sample lattice).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sonar_mast3r.io.camera import CameraModel
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.runtime import resolve_device

_SQRT3 = math.sqrt(3.0)


def skip_table(occupied: np.ndarray) -> np.ndarray:
    """Per voxel, how many ``v``-steps a ray sample there may advance without skipping an
    occupied voxel: 0 for occupied voxels, else ``max(1, floor(D - sqrt(3)))`` where ``D`` is the
    centre-to-centre distance (voxels) to the nearest occupied voxel. int16 (X, Y, Z)."""
    from scipy.ndimage import distance_transform_edt

    occ = np.asarray(occupied, dtype=bool)
    if not occ.any():
        return np.full(occ.shape, np.iinfo(np.int16).max, dtype=np.int16)
    dist = distance_transform_edt(~occ)
    skip = np.maximum(1, np.floor(dist - _SQRT3)).clip(max=np.iinfo(np.int16).max)
    skip[occ] = 0
    return skip.astype(np.int16)


class DepthRenderer:
    """Renders ray-length (or z) depth from one occupancy grid for one camera model.

    Precomputes the camera rays and the grid's skip table once; :meth:`render` then takes
    any number of poses. Use :func:`render_depth` for one-off calls.
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        camera: CameraModel,
        *,
        device: str | torch.device = "cpu",
    ) -> None:
        self.grid = grid
        self.camera = camera
        self.device = resolve_device(device)
        dev = self.device
        self.voxel = float(grid.voxel_size)
        self.shape = tuple(int(s) for s in grid.shape)
        self.origin = torch.as_tensor(np.asarray(grid.origin, dtype=np.float64), device=dev)
        table = skip_table(grid.occupied)
        self._skip = torch.as_tensor(table.reshape(-1), device=dev)
        # one free voxel (skip 1) around the grid so clamped sample indices need no test
        padded = np.pad(table, 1, constant_values=1).astype(np.float32)
        self._skip_padded = torch.as_tensor(padded.reshape(-1), device=dev)
        self._rays = camera.rays(dev, torch.float64).reshape(-1, 3).float()  # (HW, 3) unit
        self.any_occupied = bool(np.asarray(grid.occupied).any())

    @torch.no_grad()
    def render(
        self,
        T_WC: np.ndarray | torch.Tensor,
        *,
        subvoxel: bool = False,
        z_depth: bool = False,
        max_range: float | None = None,
    ) -> torch.Tensor:
        """Depth for camera-to-world poses ``T_WC`` (4, 4) or (P, 4, 4).

        Returns float32 (H, W) or (P, H, W) on the renderer's device; NaN = no hit.
        """
        dev = self.device
        T = torch.as_tensor(np.asarray(T_WC) if not torch.is_tensor(T_WC) else T_WC)
        T = T.to(dev, torch.float64)
        single = T.ndim == 2
        if single:
            T = T[None]
        if T.shape[-2:] != (4, 4):
            raise ValueError(f"T_WC must be (4, 4) or (P, 4, 4), got {tuple(T.shape)}")
        P = T.shape[0]
        H, W = self.camera.height, self.camera.width
        n = H * W
        out = torch.full((P * n,), float("nan"), dtype=torch.float64, device=dev)
        if self.any_occupied:
            d_world = torch.einsum("pij,nj->pni", T[:, :3, :3].float(), self._rays).reshape(-1, 3)
            o_world = T[:, None, :3, 3].float().expand(P, n, 3).reshape(-1, 3)
            t_hit, hit_vox = self._march(o_world, d_world, max_range)
            if subvoxel:
                t_hit = self._refine(o_world, d_world, t_hit, hit_vox)
            out = t_hit
            if z_depth:
                out = out * self._rays[:, 2].repeat(P)
        depth = out.to(torch.float32).reshape(P, H, W)
        return depth[0] if single else depth

    def _march(self, o: torch.Tensor, d: torch.Tensor, max_range: float | None):
        """First occupied sample ``t_k = k v`` of each ray; NaN and -1 where none.

        Works in voxel units: sample k of a ray is at grid coordinate ``q0 + k d``.
        """
        dev = self.device
        v = self.voxel
        _, Y, Z = self.shape
        dims = torch.as_tensor(self.shape, device=dev, dtype=torch.float32)
        q0 = (o - self.origin.float()) / v
        # slab test against the grid box [0, dims] -> sample range [k, k_end]
        inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        a = -q0 * inv
        b = (dims - q0) * inv
        k = torch.ceil(torch.minimum(a, b).amax(1).clamp_min(0.0)).clamp_min(1.0)
        k_end = torch.floor(torch.maximum(a, b).amin(1))
        if max_range is not None:
            k_end = k_end.clamp_max(math.floor(float(max_range) / v))
        n = o.shape[0]
        t_hit = torch.full((n,), float("nan"), dtype=torch.float64, device=dev)
        vox_hit = torch.full((n,), -1, dtype=torch.int64, device=dev)
        active = (k <= k_end).nonzero(as_tuple=True)[0]
        qa, da, k, k_end = q0[active], d[active], k[active], k_end[active]
        strides = torch.as_tensor([(Y + 2) * (Z + 2), Z + 2, 1], device=dev, dtype=torch.float32)
        offset = float(strides.sum())  # the padded table starts one voxel before the grid
        skip = self._skip_padded
        # Rays that finish keep iterating harmlessly (a hit has skip 0, so its k stays put)
        # until at least half of the batch is done; then the batch is compacted.
        while active.numel():
            # k never passes k_end + 1, so a sample is at most one voxel outside the grid:
            # inside the padded table without clamping
            q = torch.addcmul(qa, da, k[:, None]).floor_()
            flat = torch.addmv(torch.full_like(k, offset), q, strides).to(torch.int64)
            s = skip.index_select(0, flat)
            hit = (s == 0) & (k <= k_end)
            k += s
            done = hit | (k > k_end)
            torch.minimum(k, k_end + 1.0, out=k)
            n_done = int(done.sum())
            if 2 * n_done >= done.numel() or n_done == done.numel():
                idx = done.nonzero(as_tuple=True)[0]
                h = idx[hit[idx]]
                t_hit[active[h]] = (k[h] * v).double()
                vox_hit[active[h]] = self._unpad(flat[h])
                keep = (~done).nonzero(as_tuple=True)[0]
                active, qa, da, k, k_end = active[keep], qa[keep], da[keep], k[keep], k_end[keep]
        return t_hit, vox_hit

    def _unpad(self, flat_padded: torch.Tensor) -> torch.Tensor:
        """Flat index in the padded skip table -> flat index in the grid."""
        _, Y, Z = self.shape
        i = flat_padded // ((Y + 2) * (Z + 2)) - 1
        j = (flat_padded // (Z + 2)) % (Y + 2) - 1
        c = flat_padded % (Z + 2) - 1
        return (i * Y + j) * Z + c

    def _refine(self, o, d, t_hit, vox_hit):
        """Sub-voxel depth: the first point of ``(t_k - v, t_k]`` inside an occupied voxel.

        The segment between the last free and the first occupied sample crosses at most one
        grid plane per axis; it is cut at those crossings and the first piece whose voxel is
        occupied gives the depth (its start).
        """
        sel = (vox_hit >= 0).nonzero(as_tuple=True)[0]
        if sel.numel() == 0:
            return t_hit
        v = self.voxel
        _, Y, Z = self.shape
        dims = torch.as_tensor(self.shape, device=self.device)
        os_, ds = o[sel], d[sel]
        t1 = t_hit[sel]
        t0 = t1 - v
        q0 = (os_ + t0[:, None] * ds - self.origin) / v
        q1 = (os_ + t1[:, None] * ds - self.origin) / v
        # grid plane between q0 and q1 on each axis (if any): t of crossing, else t1
        lo, hi = torch.minimum(q0, q1), torch.maximum(q0, q1)
        plane = torch.floor(hi)
        crosses = plane > lo
        frac = (plane - q0) / torch.where((q1 - q0).abs() < 1e-12, torch.ones_like(q0), q1 - q0)
        tc = torch.where(crosses, t0[:, None] + frac * v, t1[:, None])
        events = torch.sort(torch.cat((t0[:, None], tc, t1[:, None]), 1), 1).values  # (M, 5)
        starts, ends = events[:, :-1], events[:, 1:]
        mid = 0.5 * (starts + ends)
        pts = os_[:, None, :] + mid[..., None] * ds[:, None, :]
        ijk = torch.floor((pts - self.origin) / v).to(torch.int64)
        inside = ((ijk >= 0) & (ijk < dims)).all(-1)
        ijk = torch.minimum(ijk.clamp_min(0), dims - 1)
        flat = (ijk[..., 0] * Y + ijk[..., 1]) * Z + ijk[..., 2]
        occ = (self._skip[flat] == 0) & inside & (ends > starts)
        first = torch.where(occ.any(1), occ.to(torch.int8).argmax(1), starts.shape[1] - 1)
        out = t_hit.clone()
        out[sel] = starts.gather(1, first[:, None])[:, 0]
        return out


def render_depth(
    grid: OccupancyGrid,
    camera: CameraModel,
    T_WC: np.ndarray | torch.Tensor,
    *,
    subvoxel: bool = False,
    z_depth: bool = False,
    max_range: float | None = None,
    device: str | torch.device = "cpu",
) -> torch.Tensor:
    """Acoustic depth image ``D_A = F_D(K, T_WC, V)`` (paper Sec. III-B).

    Args:
        grid: occupancy grid ``V`` (world frame).
        camera: pinhole or fisheye camera model (its ``rays()`` define the pixels).
        T_WC: camera-to-world pose(s), OpenCV camera frame, (4, 4) or (P, 4, 4).
        subvoxel: refine each hit to the exact voxel-surface crossing before the sample.
        z_depth: return z in the camera frame instead of the distance along the ray.
        max_range: ignore hits farther than this (metres along the ray).
        device: torch device.

    Returns:
        float32 (H, W) (or (P, H, W)) depth in metres; NaN where no occupied voxel is hit.
    """
    return DepthRenderer(grid, camera, device=device).render(
        T_WC, subvoxel=subvoxel, z_depth=z_depth, max_range=max_range
    )
