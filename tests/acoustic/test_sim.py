"""Cross-checks with the simulator's ground truth (conventions of poses, cameras, depth)."""

from __future__ import annotations

import numpy as np
import pytest

from sonar_mast3r.acoustic.carve import CarveConfig
from sonar_mast3r.acoustic.render import DepthRenderer


@pytest.fixture(scope="module")
def sim(sim_dataset):
    if sim_dataset.ground_truth is None or sim_dataset.ground_truth.occupancy is None:
        pytest.skip("simulated dataset without ground-truth occupancy")
    return sim_dataset


def test_render_of_true_occupancy_matches_true_depth(sim):
    """D_A rendered from the true 2 cm occupancy at the true camera poses agrees with the
    simulator's ray-length depth to about half a voxel (voxels stick out of the surface)."""
    gt = sim.ground_truth
    poses = gt.camera_poses if gt.camera_poses is not None else sim.optical.poses()
    r = DepthRenderer(gt.occupancy, sim.optical.camera)
    for k in (0, len(sim.optical.frames) // 2):
        d = r.render(poses[k], subvoxel=True).numpy()
        true = sim.optical.frames[k].depth
        m = np.isfinite(d) & np.isfinite(true)
        assert m.mean() > 0.3
        err = d[m] - true[m]
        assert np.median(np.abs(err)) < gt.occupancy.voxel_size
        assert -gt.occupancy.voxel_size < np.median(err) <= 0.002  # in front, not behind


def test_exact_carving_lands_on_the_true_surfaces(sim):
    from scipy.ndimage import distance_transform_edt

    gt = sim.ground_truth.occupancy
    extent = list(np.array(gt.shape) * gt.voxel_size - 1e-9)
    cfg = CarveConfig(voxel_size=0.05, grid_origin=list(gt.origin), grid_size=extent)
    res = cfg.setup().carve(sim.acoustic)
    c = res.grid.occupied_centers()
    assert len(c) > 100
    dist = distance_transform_edt(~gt.occupied) * gt.voxel_size
    ijk = np.floor((c - gt.origin) / gt.voxel_size).astype(int)
    ok = np.all((ijk >= 0) & (ijk < gt.shape), axis=1)
    d = dist[tuple(ijk[ok].T)]
    assert np.median(d) <= 0.04  # most carved voxels sit on (or next to) true surfaces
