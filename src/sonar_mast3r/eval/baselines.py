"""Baselines scored by the same evaluator as Sonar-MASt3R.

* **Acoustic-only** (the OASIS way, arXiv 2508.12071): the carved voxel grid is the geometry;
  camera colours are projected onto it. Every surface point is coloured from the camera frame
  that sees it from the shortest distance (the clearest view in turbid water), with a z-buffer
  against the grid itself for occlusion. Metric by construction (arm poses, sonar ranges).
* **Optical-only** (MASt3R-SLAM behaviour): see :mod:`sonar_mast3r.eval.optical_only`.

Both write a run directory that ``sonar-mast3r evaluate`` reads like any other run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field

from sonar_mast3r.io.atomic import write_json
from sonar_mast3r.io.dataset import OpticalPass
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.io.poses import invert_pose


class AcousticOnlyConfig(BaseModel):
    """How the acoustic-only baseline turns a grid into coloured points."""

    surface_spacing: float = Field(0.01, gt=0, description="points sampled on the grid surface [m]")
    frame_stride: int = Field(5, ge=1, description="use every k-th camera frame for colour")
    max_frames: int = Field(200, ge=1, description="at most this many colour frames")
    max_distance: float = Field(1.5, gt=0, description="farther views give no colour [m]")
    zbuffer_cell: int = Field(4, ge=1, description="z-buffer cell in pixels")
    default_color: tuple[int, int, int] = (128, 128, 128)


def surface_voxels(occ: np.ndarray) -> np.ndarray:
    """Occupied voxels with at least one free 6-neighbour (bool (X, Y, Z))."""
    pad = np.pad(occ, 1, constant_values=False)
    inner = np.ones_like(occ)
    for axis in range(3):
        for shift in (-1, 1):
            inner &= np.roll(pad, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return occ & ~inner


def grid_surface_points(
    grid: OccupancyGrid, spacing: float, seed: int = 0, *, observed_only: bool = False
) -> np.ndarray:
    """Points (N, 3) on the surface of the occupied region of ``grid`` (world frame).

    Uses the acoustic owner's mesher (``sonar_mast3r.acoustic.mesh.grid_to_mesh``) when it is
    available and samples its faces every ``spacing``; otherwise the centres of the surface
    voxels. ``observed_only`` keeps only the points that face observed free space: 3/4 of a
    voxel along the face normal, one side is occupied and the other was seen free by the sonar
    (``obs_count > 0``; a grid without counts counts as seen). That drops the faces nobody saw:
    the underside of the floor layer and the walls where the occupied region meets the grid's
    border.
    """
    try:
        from sonar_mast3r.acoustic.mesh import grid_to_mesh
    except ImportError:
        grid_to_mesh = None
    if grid_to_mesh is not None and grid.occupied.any():
        import trimesh

        mesh = grid_to_mesh(grid)
        if len(mesh.faces):
            n = max(1, round(float(mesh.area) / spacing**2))
            pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
            pts = np.asarray(pts, dtype=np.float64)
            if observed_only:
                pts = pts[_faces_observed_space(grid, pts, mesh.face_normals[face])]
            return pts
    return grid.centers(np.argwhere(surface_voxels(grid.occupied)))


def _faces_observed_space(grid: OccupancyGrid, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Mask (N,) of surface points with an occupied voxel on one side and an observed free
    voxel on the other (3/4 voxel along the normal, either orientation)."""
    occ = np.asarray(grid.occupied)
    obs = grid.obs_count
    # a grid without observation counts (None or all zero, e.g. ground truth): all seen
    seen = np.asarray(obs) > 0 if obs is not None and np.any(obs) else np.ones_like(occ)

    def lookup(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(occupied, observed free) of the voxels holding points q; False outside."""
        idx, inside = grid.voxel_indices(q)
        o = occ[idx[:, 0], idx[:, 1], idx[:, 2]]
        s = seen[idx[:, 0], idx[:, 1], idx[:, 2]]
        return o & inside, s & ~o & inside

    step = 0.75 * grid.voxel_size * np.asarray(normals)
    o_plus, f_plus = lookup(pts + step)
    o_minus, f_minus = lookup(pts - step)
    return (o_plus & f_minus) | (o_minus & f_plus)


def project_colors(
    points: np.ndarray,
    optical: OpticalPass,
    cfg: AcousticOnlyConfig,
    occluders: np.ndarray | None = None,
    occluder_radius: float = 0.025,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour points (N, 3) from the camera frames (arm poses) that see them closest.

    A point is seen by a frame when it projects inside the image, lies within ``max_distance``
    and is not behind the z-buffer of ``occluders`` (default: the points themselves) by more
    than ``occluder_radius``.

    Returns (uint8 colours (N, 3), bool (N,) coloured).
    """
    pts = torch.as_tensor(points, dtype=torch.float64)
    occ = pts if occluders is None else torch.as_tensor(occluders, dtype=torch.float64)
    cam = optical.camera
    idx = np.arange(0, len(optical.frames), cfg.frame_stride)
    if len(idx) > cfg.max_frames:
        idx = idx[np.linspace(0, len(idx) - 1, cfg.max_frames).round().astype(int)]
    best = torch.full((len(pts),), float("inf"), dtype=torch.float64)
    colors = torch.tensor(cfg.default_color, dtype=torch.uint8).repeat(len(pts), 1)
    c = cfg.zbuffer_cell
    gw, gh = (cam.width + c - 1) // c, (cam.height + c - 1) // c
    for i in idx:
        f = optical.frames[int(i)]
        T_CW = torch.as_tensor(invert_pose(f.pose))

        def to_cam(p, T_CW=T_CW):
            return p @ T_CW[:3, :3].T + T_CW[:3, 3]

        def cells(uv):
            cu = (uv[:, 0] + 0.5).div(c).floor().long().clamp(0, gw - 1)
            cv = (uv[:, 1] + 0.5).div(c).floor().long().clamp(0, gh - 1)
            return cv * gw + cu

        po, pp = to_cam(occ), to_cam(pts)
        uv_o, ok_o = cam.project(po.float())
        ok_o &= po[:, 2] > 0
        zbuf = torch.full((gw * gh,), float("inf"), dtype=torch.float64)
        if ok_o.any():
            zbuf.scatter_reduce_(0, cells(uv_o[ok_o]), po[ok_o].norm(dim=1), "amin")
        uv, ok = cam.project(pp.float())
        d = pp.norm(dim=1)
        ok &= (pp[:, 2] > 0) & (d < cfg.max_distance) & (d < best)
        if not ok.any():
            continue
        sel = torch.nonzero(ok).squeeze(1)
        vis = d[sel] <= zbuf[cells(uv[sel])] + occluder_radius
        sel = sel[vis]
        if len(sel) == 0:
            continue
        img = torch.as_tensor(f.image)
        u = uv[sel, 0].round().long().clamp(0, cam.width - 1)
        v = uv[sel, 1].round().long().clamp(0, cam.height - 1)
        colors[sel] = img[v, u, :3]
        best[sel] = d[sel]
    return colors.numpy(), torch.isfinite(best).numpy()


@dataclass
class BaselineRun:
    """What a baseline wrote."""

    out_dir: Path
    n_points: int
    info: dict


def acoustic_only(
    grid: OccupancyGrid,
    optical: OpticalPass | None,
    out_dir: str | Path,
    config: AcousticOnlyConfig | None = None,
) -> BaselineRun:
    """Write the acoustic-only reconstruction of ``grid`` (coloured from ``optical``) to
    ``out_dir``: ``reconstruction.ply``, ``occupancy.npz`` and ``run.json``."""
    from sonar_mast3r.eval.rundir import write_ply_points

    cfg = config or AcousticOnlyConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pts = grid_surface_points(grid, cfg.surface_spacing)
    if optical is not None and optical.frames and len(pts):
        cols, seen = project_colors(pts, optical, cfg, occluder_radius=grid.voxel_size)
    else:
        cols = np.tile(np.array(cfg.default_color, np.uint8), (len(pts), 1))
        seen = np.zeros(len(pts), bool)
    write_ply_points(out / "reconstruction.ply", pts, cols)
    grid.save(out / "occupancy.npz")
    info = {
        "method": "acoustic-only",
        "metric": True,
        "description": "OASIS-style: carved voxel grid surface, camera colours projected on it",
        "voxel_size": float(grid.voxel_size),
        "n_points": len(pts),
        "coloured_fraction": float(seen.mean()) if len(seen) else 0.0,
        "config": cfg.model_dump(),
    }
    write_json(out / "run.json", info)
    return BaselineRun(out, len(pts), info)
