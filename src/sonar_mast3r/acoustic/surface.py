"""Acoustic depth from the occupancy *ratio* field: a less biased ``D_A`` than binary voxels.

Carving marks a voxel occupied when ``occ / obs`` passes the ratio threshold (1 − false-negative
rate, 0.5 by default). The sonar's 20 deg elevation aperture smears every return over an arc, so
the voxels in front of a surface pass that threshold from some viewpoints too: the binary grid is
thicker than the surface and its first voxel along a camera ray lies in front of it. On the
simulated tank (5 cm voxels, exact ground truth) the binary first hit is 17 % short of the true
ray length (median; interquartile 0.69-0.93 of the truth), which biases the fusion's metric scale
``s_m`` by as much.

Voxels *on* the surface are seen occupied from (almost) every viewpoint, those in front of it
only from some. So the surface is better located where the ratio field, trilinearly interpolated
between voxel centres, first reaches a high ``level`` (0.95: median 0.954 of the true ray
length, interquartile 0.90-0.99, on the same data; ``docs/acoustic.md``, "Ratio surface").

Algorithm, per ray (all rays at once):

1. the trilinear field can exceed ``level`` only inside the voxels next to (3x3x3) a voxel whose
   own ratio does; the binary renderer (empty-space skipping,
   :class:`~sonar_mast3r.acoustic.render.DepthRenderer`) finds where a ray enters that set;
2. from one voxel before that entry, ``samples`` points over ``window`` voxels sample the
   trilinear field (``grid_sample``); the depth is the first crossing of ``level``, linearly
   interpolated between the two samples around it. A ray that enters the set without crossing
   within the window (it only grazed a voxel's corner) gets NaN, like a ray that hits nothing.

Depth is the distance along the ray (the paper's ``D_O = ||X||`` convention).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

from sonar_mast3r.acoustic.render import check_render_poses
from sonar_mast3r.errors import PoseError
from sonar_mast3r.io.camera import CameraModel
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.runtime import resolve_device


def occupancy_ratio(grid: OccupancyGrid) -> np.ndarray:
    """``occ_count / obs_count`` per voxel, float32 (X, Y, Z); 0 where never observed.

    Raises:
        ValueError: the grid carries no observation counts (e.g. a hand-made grid).
    """
    if grid.obs_count is None or grid.occ_count is None:
        raise ValueError("the ratio surface needs a carved grid with obs_count and occ_count")
    obs = np.asarray(grid.obs_count, dtype=np.float32)
    occ = np.asarray(grid.occ_count, dtype=np.float32)
    return np.where(obs > 0, occ / np.maximum(obs, 1.0), 0.0).astype(np.float32)


class RatioSurfaceRenderer:
    """Renders ray-length depth at the first crossing of ``level`` in the ratio field.

    Built once per (grid, camera); :meth:`render` takes any pose. Same output convention as
    :class:`~sonar_mast3r.acoustic.render.DepthRenderer`: float32 (H, W), NaN = no surface.
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        camera: CameraModel,
        *,
        level: float = 0.95,
        window: float = 4.0,
        samples: int = 32,
        device: str | torch.device = "cpu",
    ) -> None:
        from scipy.ndimage import binary_dilation

        from sonar_mast3r.acoustic.render import DepthRenderer

        if not 0.0 < level <= 1.0:
            raise ValueError(f"level must be in (0, 1], got {level}")
        if window <= 0 or samples < 2:
            raise ValueError("window must be > 0 voxels and samples >= 2")
        self.camera = camera
        self.level = float(level)
        self.device = resolve_device(device)
        self.voxel = float(grid.voxel_size)
        self.origin = torch.as_tensor(np.asarray(grid.origin, dtype=np.float64), device=self.device)
        ratio = occupancy_ratio(grid)
        self.shape = ratio.shape
        # (1, 1, X, Y, Z): grid_sample's (D, H, W) = our (X, Y, Z), coordinates given as (z, y, x)
        self._field = torch.from_numpy(ratio)[None, None].to(self.device)
        support = binary_dilation(ratio >= level, structure=np.ones((3, 3, 3), bool))
        self._entry = DepthRenderer(
            OccupancyGrid(support, np.asarray(grid.origin, dtype=np.float64), self.voxel),
            camera,
            device=self.device,
        )
        self._rays = camera.rays(self.device, torch.float64).reshape(-1, 3).float()
        # steps along the ray from the entry point, in metres
        self._steps = torch.linspace(0.0, window * self.voxel, samples, device=self.device)

    def _sample(self, P: torch.Tensor) -> torch.Tensor:
        """Trilinear ratio at points (N, S, 3) relative to the grid origin; 0 outside."""
        c = P / self.voxel - 0.5  # voxel-centre coordinates
        size = torch.tensor(self.shape, dtype=c.dtype, device=c.device)
        g = 2.0 * c / (size - 1.0).clamp_min(1.0) - 1.0
        g = g.flip(-1)[None, :, :, None]  # (1, N, S, 1, 3) as (z, y, x)
        v = F.grid_sample(self._field, g, mode="bilinear", padding_mode="zeros", align_corners=True)
        return v[0, 0, :, :, 0]

    @torch.no_grad()
    def render(self, T_WC: np.ndarray | torch.Tensor, *, max_range: float | None = None):
        """Depth (H, W) float32 for one camera-to-world pose (4, 4); NaN = no surface."""
        T = torch.as_tensor(np.asarray(T_WC) if not torch.is_tensor(T_WC) else T_WC)
        T = T.to(self.device, torch.float64)
        if T.shape != (4, 4):
            raise PoseError("<T_WC>", f"T_WC must be (4, 4), got {tuple(T.shape)}")
        check_render_poses(T[None])
        H, W = self.camera.height, self.camera.width
        out = torch.full((H * W,), float("nan"), dtype=torch.float32, device=self.device)
        if not self._entry.any_occupied:
            return out.reshape(H, W)
        # start one voxel early: the entry is only as accurate as the sample lattice (one voxel)
        t0 = self._entry.render(T, max_range=max_range).reshape(-1) - self.voxel
        sel = torch.isfinite(t0).nonzero(as_tuple=True)[0]
        if sel.numel() == 0:
            return out.reshape(H, W)
        d = self._rays[sel] @ T[:3, :3].float().T  # (N, 3) world directions
        t = t0[sel].clamp_min(0.0)[:, None] + self._steps  # (N, S)
        # relative to the grid origin, subtracted in float64: float32 world coordinates of a
        # survey datum (1e5-1e6 m) would lose the voxel
        o = (T[:3, 3] - self.origin).float()
        P = o + t[..., None] * d[:, None, :]
        v = self._sample(P)
        above = v >= self.level
        hit = above.any(1)
        k = above.to(torch.int8).argmax(1)
        kp = (k - 1).clamp_min(0)
        v1, v0 = v.gather(1, k[:, None])[:, 0], v.gather(1, kp[:, None])[:, 0]
        t1, tp = t.gather(1, k[:, None])[:, 0], t.gather(1, kp[:, None])[:, 0]
        frac = ((self.level - v0) / (v1 - v0).clamp_min(1e-6)).clamp(0.0, 1.0)
        depth = torch.where(k > 0, tp + frac * (t1 - tp), t1)
        if max_range is not None:
            hit &= depth <= max_range
        out[sel] = torch.where(hit, depth, torch.full_like(depth, float("nan")))
        return out.reshape(H, W)


__all__ = ["RatioSurfaceRenderer", "occupancy_ratio"]
