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
Cones around tiles of pixels first prove a common free start for their rays. With one camera
inside the grid (the usual case) the rays march in 4x4-pixel tiles, compacted by tiles.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from sonar_mast3r.errors import ConfigError, PoseError
from sonar_mast3r.io.camera import CameraModel
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.io.poses import validate_pose
from sonar_mast3r.runtime import resolve_device

_SQRT3 = math.sqrt(3.0)

#: Pixels per side of the tiles whose cones find a common start sample (``DepthRenderer``).
CONE_TILE = 4
#: Cone steps of the pre-pass, at most (it stops earlier once no cone advances).
CONE_ITERATIONS = 24
#: Tile sides (pixels) of the cone levels of the camera-inside pre-pass, coarse to fine;
#: each a multiple of the next, the last a multiple of CONE_TILE.
CONE_LEVELS = (16,)
#: Cone steps per level of the camera-inside pre-pass, at most (on the tank recording,
#: more steps do not bring the rays' start samples closer).
CONE_LEVEL_ITERATIONS = 16
#: A cone whose step falls to this many voxels stops (camera-inside pre-pass).
CONE_STALL = 0.5
#: Cone steps between the checks whether any cone still advances.
CONE_CHECK = 4
#: March steps between the checks for finished tiles (camera inside the grid).
MARCH_STEPS = 1
#: Fraction of finished tiles that triggers a compaction (camera inside the grid).
COMPACT = 0.25
#: No compaction below this many active tiles (camera inside the grid).
COMPACT_MIN_TILES = 64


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


def box_skip_table(occupied: np.ndarray) -> np.ndarray:
    """Like :func:`skip_table` but from the distance between voxel *cubes*, not centres.

    A sample in free voxel ``c`` that advances ``s`` steps passes points within ``s - 1``
    voxels of itself, i.e. within ``s - 1`` of the cube ``c``. So ``s`` is safe while
    ``s - 1`` is below the gap between cube ``c`` and the nearest occupied cube, which is the
    centre distance from ``c`` to the occupied set dilated by one voxel (3x3x3). This gap is
    never below ``D - sqrt(3)``, so the table skips at least as far as :func:`skip_table`.
    0 for occupied voxels, else ``max(1, floor(gap - 1e-3) + 1)``; int16 (X, Y, Z).
    """
    from scipy.ndimage import binary_dilation, distance_transform_edt

    occ = np.asarray(occupied, dtype=bool)
    if not occ.any():
        return np.full(occ.shape, np.iinfo(np.int16).max, dtype=np.int16)
    grown = binary_dilation(occ, structure=np.ones((3, 3, 3), bool))
    gap = distance_transform_edt(~grown)
    # 1e-3 voxel margin: float32 sample positions may sit a hair past a cube face
    skip = np.maximum(1, np.floor(gap - 1e-3) + 1).clip(max=np.iinfo(np.int16).max)
    skip[occ] = 0
    return skip.astype(np.int16)


def padded_gap_table(occupied: np.ndarray, pad: int = 1, walls: bool = False) -> np.ndarray:
    """Cube-to-cube gap (voxels) from every voxel of the grid padded by ``pad`` voxels to the
    nearest occupied cube (see :func:`box_skip_table`); -1 for occupied voxels.
    ``walls=True`` counts the padding as occupied too (a gap never reaches out of the grid).
    float32 (X + 2 pad, Y + 2 pad, Z + 2 pad): index ``i + pad`` is grid voxel ``i``."""
    from scipy.ndimage import binary_dilation, distance_transform_edt

    occ = np.pad(np.asarray(occupied, dtype=bool), pad, constant_values=walls)
    if not occ.any():
        return np.full(occ.shape, 1e9, dtype=np.float32)
    grown = binary_dilation(occ, structure=np.ones((3, 3, 3), bool))
    gap = distance_transform_edt(~grown).astype(np.float32)
    gap[occ] = -1.0
    return gap


def tile_cones(rays: torch.Tensor, tile: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cones around the rays of ``tile x tile`` pixel tiles.

    Args:
        rays: (H, W, 3) unit rays (camera frame).

    Returns:
        axis (T, 3) unit cone axes, chord (T,) the largest ``|r - axis|`` of a tile's rays
        (a point at distance t along a ray of the tile lies within ``t * chord`` of the axis
        point at t; inf for tiles with invalid rays), pixel_tile (H * W,) int64 tile index.
    """
    H, W, _ = rays.shape
    tw = -(-W // tile)
    dev = rays.device
    ty = torch.arange(H, device=dev) // tile
    tx = torch.arange(W, device=dev) // tile
    pixel_tile = (ty[:, None] * tw + tx[None, :]).reshape(-1)
    n_tiles = int(pixel_tile.max()) + 1
    r = rays.reshape(-1, 3).double()
    bad = ~torch.isfinite(r).all(1)
    r = torch.where(bad[:, None], 0.0, r)
    axis = torch.zeros((n_tiles, 3), dtype=r.dtype, device=dev).index_add_(0, pixel_tile, r)
    norm = axis.norm(dim=1, keepdim=True)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=r.dtype, device=dev)  # same device: CUDA too
    axis = torch.where(norm > 0, axis / norm.clamp_min(1e-300), up)
    chord = (r - axis[pixel_tile]).norm(dim=1)
    chord = torch.where(bad, torch.inf, chord)
    chord = torch.zeros(n_tiles, dtype=r.dtype, device=dev).scatter_reduce_(
        0, pixel_tile, chord, "amax"
    )
    return axis.float(), chord.float(), pixel_tile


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
        table = box_skip_table(grid.occupied)
        self._skip = torch.as_tensor(table.reshape(-1), device=dev)
        rays = camera.rays(dev, torch.float64)
        self._rays = rays.reshape(-1, 3).float()  # (HW, 3) unit
        self.any_occupied = bool(np.asarray(grid.occupied).any())
        self._setup_inside(table, rays)

    @functools.cached_property
    def _general(self) -> tuple[torch.Tensor, ...]:
        """Tables of :meth:`_march` (built on its first use): the skip table padded by one
        free voxel (skip 1; clamped sample indices need no test), the padded gap table and
        the tile cones of the pre-pass (a cone per tile of pixels proves a start sample for
        all its rays)."""
        dev = self.device
        table = self._skip.view(self.shape).cpu().numpy()
        padded = np.pad(table, 1, constant_values=1).astype(np.float32)
        gap = padded_gap_table(self.grid.occupied)
        rays = self.camera.rays(dev, torch.float64)
        return (
            torch.as_tensor(padded.reshape(-1), device=dev),
            torch.as_tensor(gap.reshape(-1), device=dev),
            *tile_cones(rays, CONE_TILE),
        )

    def _setup_inside(self, table: np.ndarray, rays: torch.Tensor) -> None:
        """Tables and tile-ordered rays of :meth:`_march_inside` (one camera inside the grid).

        Both tables are padded by two voxel layers and looked up at ``strides . i`` from a
        view that starts at the flat offset of voxel (1, 1, 1): ``i`` is then a voxel of the
        one-voxel-padded coordinates the samples are computed in (as in :meth:`_march`).
        """
        dev = self.device
        X, Y, Z = self.shape
        # skip table whose padding stops a ray: -0.0 (a miss) versus +0.0 (a hit, occupied);
        # a skip is capped so that a sample never lands beyond the padding, whatever its
        # direction: indices need no clamp, and truncation equals floor (coordinates > -1)
        caps = [np.minimum(np.arange(c) + 1, c - np.arange(c)) for c in self.shape]
        cap = np.minimum(
            np.minimum(caps[0][:, None, None], caps[1][None, :, None]), caps[2][None, None, :]
        )
        stop = np.full((X + 4, Y + 4, Z + 4), -0.0, dtype=np.float32)
        stop[2:-2, 2:-2, 2:-2] = np.minimum(table, cap)
        sy, sx = Z + 4, (Y + 4) * (Z + 4)
        off = sx + sy + 1
        self._in_strides = (sx, sy)
        self._in_stop = torch.as_tensor(stop.reshape(-1), device=dev)[off:]
        # cone gaps with the padding as walls: a cone never leaves the grid
        gap = padded_gap_table(self.grid.occupied, pad=2, walls=True)
        self._in_gap = torch.as_tensor(gap.reshape(-1), device=dev)[off:]
        # rays in tile order (tile row, tile column, row, column): a march tile is one row
        # of CONE_TILE**2 rays; the image is padded to whole tiles with its last row / column
        t = CONE_TILE
        H, W, _ = rays.shape
        Hp, Wp = -(-H // t) * t, -(-W // t) * t
        rows = torch.arange(Hp, device=dev).clamp_max(H - 1)
        cols = torch.arange(Wp, device=dev).clamp_max(W - 1)
        padded = rays[rows][:, cols]
        tiled = padded.reshape(Hp // t, t, Wp // t, t, 3).permute(0, 2, 1, 3, 4)
        self._in_rays = tiled.reshape(-1, 3).float()
        self._in_tiles = (Hp // t, Wp // t)
        # cone levels, coarse to fine: a tile's cone goes on from its parent tile's t
        self._in_cones = []
        prev = None
        for size in CONE_LEVELS:
            axis, chord, pixel_tile = tile_cones(padded, size)
            inv = 1.0 / (1.0 + chord)
            parent = None if prev is None else prev[::size, ::size].reshape(-1)
            self._in_cones.append((axis, inv, -0.01 * inv, -chord * inv, parent))  # see _cones
            prev = pixel_tile.view(Hp, Wp)
        self._in_cone_of_tile = prev[::t, ::t].reshape(-1)  # last-level cone of a march tile
        self._work: tuple[torch.Tensor, ...] | None = None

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
        ``max_range``: a positive length in metres (infinity = no limit), else a ConfigError.
        """
        max_range = check_max_range(max_range)
        dev = self.device
        T = torch.as_tensor(np.asarray(T_WC) if not torch.is_tensor(T_WC) else T_WC)
        T = T.to(dev, torch.float64)
        single = T.ndim == 2
        if single:
            T = T[None]
        check_render_poses(T)
        P = T.shape[0]
        H, W = self.camera.height, self.camera.width
        n = H * W
        if not self.any_occupied:
            out = torch.full((P * n,), float("nan"), dtype=torch.float32, device=dev)
        else:
            o_world = T[:, :3, 3]
            R = T[:, :3, :3].float()
            # +1: the padded tables start one voxel before the grid
            # subtract in float64: float32 world coordinates lose the voxel far from 0
            q0 = ((o_world - self.origin) / self.voxel).float().T[:, :, None] + 1.0
            dims = torch.as_tensor(self.shape, device=dev, dtype=torch.float32)[:, None, None]
            d_world = None
            if P == 1 and max_range is None and bool(((q0 >= 1.0) & (q0 < dims + 1.0)).all()):
                out = self._march_inside(q0[:, 0], R)
            else:
                d_world = self._world_rays(R)
                out = self._march(q0, d_world, max_range, R)
            if subvoxel or z_depth:
                out = out.double()  # the inside march gives float32 (exact in float64)
            if subvoxel:
                sel = torch.isfinite(out).nonzero(as_tuple=True)[0]
                if sel.numel():
                    if d_world is None:
                        d_world = self._world_rays(R)
                    os_ = (o_world - self.origin).float()[sel // n]  # grid-relative
                    ds = d_world.reshape(3, -1).index_select(1, sel).T
                    out[sel] = self._refine(os_, ds, out[sel])
            if z_depth:
                out = out * self._rays[:, 2].repeat(P)
        depth = out.to(torch.float32).reshape(P, H, W)
        return depth[0] if single else depth

    def _world_rays(self, R: torch.Tensor) -> torch.Tensor:
        """(3, P, n) world ray directions for rotations ``R`` (P, 3, 3): a row per axis."""
        return torch.matmul(R, self._rays.T).permute(1, 0, 2).contiguous()

    def _cone_start(self, q0: torch.Tensor, T_rot: torch.Tensor) -> torch.Tensor:
        """First sample each tile's rays must test: float32 (P, T) ``floor(t) + 1``.

        Cone marching (voxel units) along the tile axis from the camera: at axis point
        ``t``, every point within the gap ``G`` of its voxel's cube is free, and a tile's
        rays at ``t' in [t, t + s]`` stay within ``s + t' * chord`` of that point, so
        ``s = (G - t * chord) / (1 + chord)`` (less a float margin) is proven free for all of
        them. A cone stops when its step falls under half a voxel.
        """
        dev = self.device
        _, Y, Z = self.shape
        sy, sx = float(Z + 2), float((Y + 2) * (Z + 2))
        _, gap_padded, cone_axis, chord, _ = self._general
        axis = torch.matmul(T_rot, cone_axis.T).permute(1, 0, 2).contiguous()  # (3,P,T)
        inv = 1.0 / (1.0 + chord)
        hi = tuple(float(c) + 1.0 for c in self.shape)  # last padded voxel per axis
        P, nt = axis.shape[1], axis.shape[2]
        t = torch.zeros((P, nt), dtype=torch.float32, device=dev)
        b0 = torch.empty_like(t)
        fl = torch.empty_like(t)
        step = torch.empty_like(t)
        ix = torch.empty((P, nt), dtype=torch.int32, device=dev)
        for it in range(CONE_ITERATIONS):
            # voxel of the axis point, clamped into the padded grid (a point outside is
            # farther from every occupied cube than its projection onto the box)
            torch.addcmul(q0[0], axis[0], t, out=b0).clamp_(0.0, hi[0]).floor_()
            torch.mul(b0, sx, out=fl)
            torch.addcmul(q0[1], axis[1], t, out=b0).clamp_(0.0, hi[1]).floor_()
            fl.add_(b0, alpha=sy)
            torch.addcmul(q0[2], axis[2], t, out=b0).clamp_(0.0, hi[2]).floor_()
            fl.add_(b0)
            ix.copy_(fl)
            torch.index_select(gap_padded, 0, ix.reshape(-1), out=step.reshape(-1))
            # 0.01 voxel margin for float32 positions
            step.sub_(0.01).addcmul_(t, chord, value=-1.0).mul_(inv)
            step.masked_fill_(step < 0.5, 0.0)  # a stalled cone stays where it is
            t.add_(step)
            if it % 4 == 3 and not bool((step > 0).any()):
                break
        return t.floor_().add_(1.0)

    def _march(
        self, q0: torch.Tensor, d: torch.Tensor, max_range: float | None, T_rot: torch.Tensor
    ) -> torch.Tensor:
        """First occupied sample ``t_k = k v`` of each ray; NaN where none.

        ``q0`` (3, P, 1) camera centres in padded voxel coordinates (grid voxel ``i`` spans
        ``[i + 1, i + 2)``), ``d`` (3, P, n) unit world directions; returns (P * n,) float64.
        Works in voxel units: sample k of a ray is at padded coordinate ``q0 + k d``.
        The ray state is kept as rows of one (8, m) tensor (contiguous rows vectorize; one
        gather compacts it) and every per-sample op writes into preallocated buffers.
        """
        dev = self.device
        v = self.voxel
        _, Y, Z = self.shape
        P, n = d.shape[1], d.shape[2]
        N = P * n
        dims = torch.as_tensor(self.shape, device=dev, dtype=torch.float32)[:, None, None]
        skip, *_, pixel_tile = self._general
        k_cone = self._cone_start(q0, T_rot).index_select(1, pixel_tile)
        state = torch.empty((8, P, n), dtype=torch.float32, device=dev)
        state[0:3] = q0
        state[3:6] = d
        k, k_stop = state[6], state[7]
        # slab test against the (unpadded) grid box [1, dims + 1] -> samples k .. k_stop - 1.
        # k_stop = ceil(t_exit): the first sample at or beyond the exit, still inside the
        # one-voxel padding (floor(t_exit) + 1 would leave it on an exact plane exit).
        inv = torch.where(d.abs() < 1e-12, 1e-12, d).reciprocal_()
        a = (1.0 - q0) * inv
        b = (dims + 1.0 - q0) * inv
        torch.amax(torch.minimum(a, b), 0, out=k)
        k.clamp_min_(0.0).ceil_().clamp_min_(1.0)
        torch.amin(torch.maximum(a, b), 0, out=k_stop).ceil_()
        torch.maximum(k, k_cone, out=k)  # samples the cones proved free need no test
        if max_range is not None:  # the tolerance keeps a sample lying at max_range
            k_stop.clamp_max_(math.floor(float(max_range) / v + 1e-9) + 1)
        state = state.reshape(8, N)
        t_hit = torch.full((N,), float("nan"), dtype=torch.float64, device=dev)
        live = state[6] < state[7]
        active = None  # None: all N rays, in order (the usual case with the camera in the grid)
        if not bool(live.all()):
            active = live.nonzero(as_tuple=True)[0]
            if active.numel() == 0:
                return t_hit
            state = state.index_select(1, active)
        sy, sx = float(Z + 2), float((Y + 2) * (Z + 2))
        m0 = state.shape[1]
        buf = torch.empty(m0, dtype=torch.float32, device=dev)
        flat = torch.empty_like(buf)
        sk = torch.empty_like(buf)
        idx = torch.empty(m0, dtype=torch.int32, device=dev)
        # Rays that finish keep stepping harmlessly (a hit has skip 0, so its k stays put;
        # an exit is clamped to k_stop, at most one voxel outside the grid: inside the padded
        # table). Two steps run between the checks for finished rays; once half of the
        # batch is done, the batch is compacted.
        while True:
            m = state.shape[1]
            kk, ks = state[6], state[7]
            b0, fl, ix, s = buf[:m], flat[:m], idx[:m], sk[:m]
            for _ in range(2):
                torch.addcmul(state[0], state[3], kk, out=b0).floor_()
                torch.mul(b0, sx, out=fl)
                torch.addcmul(state[1], state[4], kk, out=b0).floor_()
                fl.add_(b0, alpha=sy)
                torch.addcmul(state[2], state[5], kk, out=b0).floor_()
                fl.add_(b0)
                ix.copy_(fl)
                torch.index_select(skip, 0, ix, out=s)
                kk.add_(s)
                torch.minimum(kk, ks, out=kk)
            # s is the skip at the last sample tested, which is at k (hit) or before it
            hit = (s == 0) & (kk < ks)
            done = hit | (kk >= ks)
            n_done = int(done.count_nonzero())
            if 2 * n_done >= m or n_done == m:
                # every active ray's current answer; rays still marching are written again
                res = torch.where(hit, kk * v, float("nan")).double()
                if active is None:
                    t_hit.copy_(res)
                else:
                    t_hit[active] = res
                keep = (~done).nonzero(as_tuple=True)[0]
                if keep.numel() == 0:
                    return t_hit
                active = keep if active is None else active[keep]
                state = state.index_select(1, keep)

    def _cones(self, q: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """First sample each march tile's rays must test (camera inside the grid): float32
        (T,) ``floor(t) + 1``, by the cone marching of :meth:`_cone_start`.

        The levels of ``CONE_LEVELS`` march in turn, each tile from its parent tile's ``t``
        (its rays are among the parent's, so their samples up to that ``t`` are proven free).
        The gap table's walls keep every cone point inside the grid: no clamp is needed, and
        truncation to int32 is the floor.
        """
        sx, sy = self._in_strides
        t = torch.zeros(1, dtype=torch.float32, device=self.device)
        for axis_c, inv, c0, mc, parent in self._in_cones:
            t = t.expand(len(inv)).clone() if parent is None else t.index_select(0, parent)
            axis = torch.matmul(R, axis_c.T)[0]  # (3, nt) world
            pos = torch.empty_like(axis)
            ijk = pos.view(torch.int32)  # converted in place
            gap, step = torch.empty_like(t), torch.empty_like(t)
            for it in range(CONE_LEVEL_ITERATIONS):
                ijk.copy_(torch.addcmul(q, axis, t, out=pos))
                ix = ijk[2].add_(ijk[1], alpha=sy).add_(ijk[0], alpha=sx)
                torch.index_select(self._in_gap, 0, ix, out=gap)
                # step = (gap - 0.01 - t * chord) / (1 + chord), see _cone_start
                torch.addcmul(c0, t, mc, out=step).addcmul_(gap, inv)
                torch.nn.functional.threshold_(step, CONE_STALL, 0.0)  # a stalled cone stops
                t.add_(step)
                if it % CONE_CHECK == CONE_CHECK - 1 and not float(step.max()) > 0.0:
                    break
        return t.floor_().add_(1.0).index_select(0, self._in_cone_of_tile)

    def _march_inside(self, q0: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """:meth:`_march` for one camera inside the grid (no range limit); (n,) float32.

        ``q0`` (3, 1) padded voxel coordinates of the camera, ``R`` (1, 3, 3) its rotation.
        Rays march in tiles of ``CONE_TILE x CONE_TILE`` pixels (one row of the state per
        tile) from their tile's cone start. A ray cannot come back into the grid once out,
        so the skip table's padding (skip -0.0) stops it as a miss, as an occupied voxel
        (skip +0.0) stops it as a hit: a stopped ray keeps stepping in place. A tile is done
        when all its rays stopped; once a fraction ``COMPACT`` of the tiles is done, the
        others are compacted (a tile's rays finish after similar numbers of steps: few
        wasted steps, and the compaction selects tiles, 16 times fewer than rays).
        """
        dev = self.device
        v = self.voxel
        sx, sy = self._in_strides
        stop = self._in_stop
        per = CONE_TILE * CONE_TILE
        n = self._in_rays.shape[0]
        nt = n // per
        # work buffers, kept for the next image (fresh ones would fault in every page)
        if self._work is None or self._work[0].numel() != n:
            f32 = torch.float32
            self._work = (
                torch.empty(n, dtype=f32, device=dev),  # per ray: its depth, negative = miss
                torch.empty(3 * n, dtype=f32, device=dev),
                torch.empty(5 * n, dtype=f32, device=dev),  # state, two buffers
                torch.empty(5 * n, dtype=f32, device=dev),
                torch.ones(per, dtype=f32, device=dev),
            )
        k_hit, buf, st_a, st_b, ones = self._work
        # state rows: dx, dy, dz, k, and the skip at the last sample; (5, tiles, per)
        state = st_a.view(5, nt, per)
        # world directions (bit for bit those of _world_rays: each ray's product is its own)
        torch.matmul(R[0], self._in_rays.T, out=st_a[: 3 * n].view(3, n))
        state[3] = self._cones(q0, R)[:, None]
        spare = st_b
        tiles = None  # state tile -> image tile; None: all tiles, in order

        def finish(state: torch.Tensor, tiles: torch.Tensor | None, sel: torch.Tensor | None):
            """Depth ``k v`` (negative for a miss) of the rays of state tiles ``sel`` (None:
            all) into ``k_hit``."""
            ks = state[3:5] if sel is None else state[3:5].index_select(1, sel)
            res = torch.mul(ks[0], v)
            # a stopped ray's skip is +0.0 (hit) or -0.0 (miss): its sign bit goes to k v
            res.view(torch.int32).bitwise_or_(ks[1].view(torch.int32))
            if tiles is not None:
                sel = tiles if sel is None else tiles.index_select(0, sel)
            if sel is None:
                k_hit.view(nt, per).copy_(res)
            else:
                k_hit.view(nt, per).index_copy_(0, sel, res)

        steps = 2  # few rays stop at their first sample: two steps before the first check
        while True:
            mt = state.shape[1]
            m = mt * per
            rows = state.view(5, m)
            d3, kk, s = rows[:3], rows[3], rows[4]
            b3 = buf[: 3 * m].view(3, m)
            i3 = b3.view(torch.int32)  # converted in place: less memory to stream
            ix, iy, iz = i3.unbind(0)
            for _ in range(steps):
                # the op of _march: a fused multiply-add (CUDA) rounds once, mul + add twice
                torch.addcmul(q0, d3, kk, out=b3)
                i3.copy_(b3)  # truncation: floor for coordinates > -1 (the skip cap)
                flat = iz.add_(iy, alpha=sy).add_(ix, alpha=sx)
                torch.index_select(stop, 0, flat, out=s)
                kk.add_(s)
            steps = MARCH_STEPS
            # skips are >= 0: a tile's sum is 0 exactly when all its rays have stopped
            busy = torch.mv(s.view(mt, per), ones)
            n_busy = int(busy.count_nonzero())
            if n_busy == 0:
                finish(state, tiles, None)
                break
            # compact once enough tiles are done (not at the tail, where a step costs little)
            if mt - n_busy < COMPACT * mt or mt < COMPACT_MIN_TILES:
                continue
            finish(state, tiles, (busy == 0.0).nonzero(as_tuple=True)[0])
            keep = busy.nonzero(as_tuple=True)[0]
            tiles = keep if tiles is None else tiles.index_select(0, keep)
            nxt = spare[: 5 * len(keep) * per].view(5, len(keep), per)
            torch.index_select(state[:4], 1, keep, out=nxt[:4])  # the skips get rewritten
            spare = st_b if nxt.data_ptr() == st_a.data_ptr() else st_a
            state = nxt
        # a miss (negative) -> NaN, then back to pixel order
        th, tw = self._in_tiles
        torch.nn.functional.threshold_(k_hit, 0.0, float("nan"))
        img = torch.empty((th * CONE_TILE, tw * CONE_TILE), dtype=torch.float32, device=dev)
        img.view(th, CONE_TILE, tw, CONE_TILE).copy_(
            k_hit.view(th, tw, CONE_TILE, CONE_TILE).permute(0, 2, 1, 3)
        )
        return img[: self.camera.height, : self.camera.width].reshape(-1)

    def _refine(self, os_: torch.Tensor, ds: torch.Tensor, t1: torch.Tensor) -> torch.Tensor:
        """Sub-voxel depth: the first point of ``(t_k - v, t_k]`` inside an occupied voxel.

        The segment between the last free and the first occupied sample crosses at most one
        grid plane per axis; it is cut at those crossings and the first piece whose voxel is
        occupied gives the depth (its start).
        """
        v = self.voxel
        _, Y, Z = self.shape
        dims = torch.as_tensor(self.shape, device=self.device)
        t0 = t1 - v
        q0 = (os_ + t0[:, None] * ds) / v  # os_: camera centres relative to the grid origin
        q1 = (os_ + t1[:, None] * ds) / v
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
        ijk = torch.floor(pts / v).to(torch.int64)
        inside = ((ijk >= 0) & (ijk < dims)).all(-1)
        ijk = torch.minimum(ijk.clamp_min(0), dims - 1)
        flat = (ijk[..., 0] * Y + ijk[..., 1]) * Z + ijk[..., 2]
        occ = (self._skip[flat] == 0) & inside & (ends > starts)
        first = torch.where(occ.any(1), occ.to(torch.int8).argmax(1), starts.shape[1] - 1)
        return starts.gather(1, first[:, None])[:, 0]


def check_render_poses(T: torch.Tensor) -> None:
    """Camera-to-world poses (P, 4, 4) must be finite rigid transforms: a scaled or sheared
    rotation would march rays of the wrong length (wrong depths, no error) and a NaN pose
    would index outside the grid. :class:`PoseError` names the first bad pose."""
    if T.ndim != 3 or T.shape[-2:] != (4, 4):
        shape = tuple(T.shape[1:]) if T.ndim == 3 and T.shape[0] == 1 else tuple(T.shape)
        raise PoseError("<T_WC>", f"T_WC must be (4, 4) or (P, 4, 4), got {shape}")
    M = T.detach().to("cpu", torch.float64).numpy()
    for k, pose in enumerate(M):  # a few poses per call: the rays are the cost, not this
        validate_pose(pose, "<T_WC>", "camera pose" if len(M) == 1 else f"camera pose {k}")


def check_max_range(max_range: float | None) -> float | None:
    """``max_range`` as a finite positive float, or None for no limit (None or infinity)."""
    if max_range is None:
        return None
    try:
        r = float(max_range)
    except (TypeError, ValueError):
        r = math.nan
    if not r > 0:
        raise ConfigError(f"max range must be a positive length in metres, got {max_range!r}")
    return None if math.isinf(r) else r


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
