"""The ratio-field acoustic surface (acoustic.surface) on analytic grids with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.acoustic.render import render_depth
from sonar_mast3r.acoustic.surface import RatioSurfaceRenderer, occupancy_ratio
from sonar_mast3r.fusion.pipeline import GridDepth
from sonar_mast3r.io import OccupancyGrid, PinholeCamera

V = 0.05


def smeared_floor() -> OccupancyGrid:
    """A floor slab (z indices 9-10, ratio 1) under two voxel layers seen occupied 60 % of the
    time (the elevation smear of carving), in a 40^3 grid of 5 cm voxels at the origin."""
    obs = np.full((40, 40, 40), 10, np.int32)
    occ = np.zeros_like(obs)
    occ[:, :, 9:11] = 10
    occ[:, :, 11:13] = 6
    ratio = occ / obs
    return OccupancyGrid(ratio > 0.5, np.zeros(3), V, obs, occ)


def looking_down(x: float, y: float, height: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z (forward) = world -z
    T[:3, 3] = (x, y, height)
    return T


CAM = PinholeCamera(33, 25, 40.0, 40.0, 16.0, 12.0)


def expected_surface_z(level: float) -> float:
    """Crossing of ``level`` between the centres of z index 11 (ratio 0.6) and 10 (ratio 1)."""
    z_hi, z_lo = (11.5) * V, (10.5) * V
    return z_hi - (level - 0.6) / (1.0 - 0.6) * (z_hi - z_lo)


@pytest.mark.parametrize("level", [0.8, 0.95])
def test_nadir_ray_finds_the_ratio_crossing_not_the_smear(level):
    grid = smeared_floor()
    T = looking_down(1.0, 1.0, 1.5)
    r = RatioSurfaceRenderer(grid, CAM, level=level)
    d = r.render(T)
    centre = float(d[12, 16])
    assert centre == pytest.approx(1.5 - expected_surface_z(level), abs=2e-3)
    # the binary grid's first hit is the top of the smear (to the renderer's one-voxel lattice)
    binary = float(render_depth(grid, CAM, T)[12, 16])
    assert 1.5 - 13 * V - 1e-6 <= binary <= 1.5 - 12 * V + 1e-6
    assert centre - binary > 0.9 * V


def test_oblique_rays_hit_the_same_plane():
    grid = smeared_floor()
    T = looking_down(1.0, 1.0, 1.5)
    d = RatioSurfaceRenderer(grid, CAM, level=0.95).render(T)
    rays = CAM.rays("cpu", torch.float64).reshape(CAM.height, CAM.width, 3).numpy()
    z_world = 1.5 - d.numpy() * rays[..., 2]  # camera z points down
    ok = np.isfinite(z_world)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(z_world[ok], expected_surface_z(0.95), atol=4e-3)


def test_no_surface_is_nan_and_max_range_applies():
    grid = smeared_floor()
    up = np.eye(4)
    up[:3, 3] = (1.0, 1.0, 1.5)  # camera z = world +z: looks away from the floor
    r = RatioSurfaceRenderer(grid, CAM, level=0.95)
    assert torch.isnan(r.render(up)).all()
    assert torch.isnan(r.render(looking_down(1.0, 1.0, 1.5), max_range=0.5)).all()


def test_counts_required_and_gridddepth_falls_back():
    g = smeared_floor()
    bare = OccupancyGrid(g.occupied, g.origin, V)
    with pytest.raises(ValueError, match="obs_count"):
        occupancy_ratio(bare)
    with pytest.raises(ValueError, match="level"):
        RatioSurfaceRenderer(g, CAM, level=0.0)
    assert GridDepth(bare, surface="ratio").surface == "occupancy"
    zero = OccupancyGrid(g.occupied, g.origin, V, np.zeros_like(g.obs_count), g.occ_count)
    assert GridDepth(zero, surface="ratio").surface == "occupancy"
    gd = GridDepth(g, surface="ratio", level=0.95)
    d = gd(CAM, looking_down(1.0, 1.0, 1.5))
    assert float(d[12, 16]) == pytest.approx(1.5 - expected_surface_z(0.95), abs=2e-3)
