from __future__ import annotations

import json

import numpy as np

from sonar_mast3r.eval.baselines import acoustic_only, surface_voxels
from sonar_mast3r.eval.rundir import load_run
from sonar_mast3r.io.camera import CameraFrame, PinholeCamera
from sonar_mast3r.io.dataset import OpticalPass
from sonar_mast3r.io.grid import OccupancyGrid


def test_surface_voxels_of_a_solid_cube():
    occ = np.zeros((7, 7, 7), bool)
    occ[1:6, 1:6, 1:6] = True
    s = surface_voxels(occ)
    assert s.sum() == 5**3 - 3**3 and not s[3, 3, 3]


def test_acoustic_only_colours_the_visible_top(tmp_path):
    occ = np.zeros((20, 20, 10), bool)
    occ[:, :, 0] = True  # floor
    occ[8:12, 8:12, 1:4] = True  # a block on it
    grid = OccupancyGrid(occ, np.array([-0.5, -0.5, -0.05]), 0.05)
    cam = PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5)
    # camera 1 m above the block, looking straight down (z_cam = -z_world)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 1.0]
    img = np.zeros((48, 64, 3), np.uint8)
    img[..., 0] = 200
    optical = OpticalPass(cam, [CameraFrame(img, 0.0, T, 0)])
    run = acoustic_only(grid, optical, tmp_path / "ac")
    assert run.n_points > 0
    out = load_run(tmp_path / "ac")
    assert out.grid is not None and out.points is not None
    red = out.colors[:, 0] == 200
    top = out.points[:, 2] > 0.1  # the block's top face
    assert red[top].mean() > 0.9
    # the floor under the block is hidden by it and never coloured
    under = (np.abs(out.points[:, 0]) < 0.05) & (np.abs(out.points[:, 1]) < 0.05)
    under &= out.points[:, 2] < 0.0
    assert not red[under].any()
    assert json.loads((tmp_path / "ac" / "run.json").read_text())["method"] == "acoustic-only"


def test_observed_surface_drops_unseen_faces():
    """A floor slab seen from above: the top face stays, the underside and the faces at the
    grid's border (nobody saw beyond them) go."""
    from sonar_mast3r.eval.baselines import grid_surface_points
    from sonar_mast3r.io.grid import OccupancyGrid

    occ = np.zeros((20, 20, 10), bool)
    occ[:, :, 2:4] = True  # a slab through the whole grid, 2 voxels thick
    obs = np.zeros(occ.shape, np.int32)
    obs[:, :, 2:] = 5  # the sonar saw the slab and the water above it, nothing below
    grid = OccupancyGrid(occ, np.zeros(3), 0.05, obs, occ.astype(np.int32) * 5)
    allp = grid_surface_points(grid, 0.01)
    seen = grid_surface_points(grid, 0.01, observed_only=True)
    top = 0.20  # z of the slab's top face
    assert np.any(np.abs(allp[:, 2] - 0.10) < 1e-6)  # the full mesh has the underside
    assert len(seen) > 0.8 * (allp[:, 2] > top - 1e-6).sum()
    assert np.all(np.abs(seen[:, 2] - top) < 0.026)  # the top face only (within half a voxel)
