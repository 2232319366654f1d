"""Acoustic carving (exact mode) of a simulated sweep recovers the ground-truth occupancy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree

from sonar_mast3r.sim import SimConfig
from sonar_mast3r.sim.groundtruth import occupancy_grid
from sonar_mast3r.sim.simulate import Simulator

carve_mod = pytest.importorskip("sonar_mast3r.acoustic.carve")


def test_carve_recovers_gt_occupancy(sim_dataset):
    ds = sim_dataset
    vox = 0.05
    res = carve_mod.carve(
        ds.acoustic,
        carve_mod.CarveConfig(
            voxel_size=vox, grid_origin=[-0.45, -0.7, -0.1], grid_size=[1.3, 1.4, 0.7]
        ),
    )
    g = res.grid
    scene = Simulator(SimConfig.model_validate(ds.metadata["sim"]["config"])).scene
    hi = g.origin + np.array(g.shape) * vox
    gt = occupancy_grid(scene, vox, g.origin, hi, kind="surface").occupied
    obs = g.obs_count > 0
    est, ref = g.occupied & obs, gt & obs
    union = (est | ref).sum()
    iou = (est & ref).sum() / union
    iou_1 = (est & binary_dilation(ref)).sum() / union  # one-voxel tolerance
    recall = (ref & binary_dilation(est)).sum() / ref.sum()
    pts = scene.scene_mesh().sample(200_000, seed=0)
    pts = pts[np.all((pts >= g.origin) & (pts < hi), 1)]
    dist, _ = cKDTree(pts).query(g.occupied_centers())
    print(
        f"carve: IoU {iou:.3f}, IoU(1 voxel) {iou_1:.3f}, recall(1 voxel) {recall:.3f}, "
        f"surface distance mean {dist.mean():.3f} m median {np.median(dist):.3f} m"
    )
    assert iou_1 > 0.4 and recall > 0.7
    assert np.median(dist) < vox
