from __future__ import annotations

import numpy as np
import pytest

from sonar_mast3r.eval.metrics import (
    grid_iou,
    points_to_grid,
    sample_surface,
    surface_iou,
    surface_metrics,
    threshold_key,
)
from sonar_mast3r.io.grid import OccupancyGrid
from tests.eval.conftest import noisy_samples


def test_sample_surface_density_and_roi(toy_mesh):
    pts = sample_surface(toy_mesh, 0.005, lo=np.array([0, 0, -1]), hi=np.array([1, 1, 1]))
    assert len(pts) > 1000
    assert np.all(pts[:, :2] >= 0)
    # ~ 1 / spacing^2 per m^2 over the cropped area (floor quarter ~0.35 m^2 + box top/sides)
    full = sample_surface(toy_mesh, 0.005)
    assert len(full) == pytest.approx(toy_mesh.area / 0.005**2, rel=0.01)


def test_a_face_crossing_the_roi_with_every_vertex_outside_is_sampled():
    """A tall wall from below to above the ROI (the tank's wall) keeps its part inside."""
    import trimesh

    wall = trimesh.Trimesh(
        vertices=[[0.5, -1, -1], [0.5, 1, -1], [0.5, 1, 2], [0.5, -1, 2]],
        faces=[[0, 1, 2], [0, 2, 3]],
    )
    lo, hi = np.array([0.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.5])
    pts = sample_surface(wall, 0.01, lo=lo, hi=hi)
    assert len(pts) == pytest.approx(0.5 / 0.01**2, rel=0.05)  # the 1 m x 0.5 m inside
    assert np.all((pts >= lo) & (pts <= hi))


def test_exact_reconstruction_scores_high(toy_mesh):
    gt = sample_surface(toy_mesh, 0.005, seed=0)
    rec = noisy_samples(toy_mesh, 30_000, 0.002)
    m = surface_metrics(rec, gt, (0.01, 0.02, 0.05))
    assert m.accuracy.mean < 0.004
    assert m.completeness.mean < 0.005
    assert m.fscore["1cm"] > 0.97
    assert m.chamfer_l1 == pytest.approx((m.accuracy.mean + m.completeness.mean) / 2)


def test_noise_and_missing_parts_degrade_the_right_metric(toy_mesh):
    gt = sample_surface(toy_mesh, 0.005, seed=0)
    rec = noisy_samples(toy_mesh, 30_000, 0.001)
    half = rec[rec[:, 0] < 0.2]  # half the scene missing: completeness suffers, accuracy not
    m_full = surface_metrics(rec, gt, (0.01,))
    m_half = surface_metrics(half, gt, (0.01,))
    assert m_half.accuracy.mean == pytest.approx(m_full.accuracy.mean, rel=0.3)
    assert m_half.recall["1cm"] < 0.7 * m_full.recall["1cm"]
    assert m_half.completeness.mean > 5 * m_full.completeness.mean
    shifted = rec + np.array([0, 0, 0.03])
    m_shift = surface_metrics(shifted, gt, (0.01, 0.05))
    assert m_shift.precision["1cm"] < 0.5 and m_shift.precision["5cm"] > 0.9


def test_empty_reconstruction_reports_nothing(toy_mesh):
    gt = sample_surface(toy_mesh, 0.01)
    m = surface_metrics(np.zeros((0, 3)), gt, (0.01,))
    assert m.n_points == 0 and np.isnan(m.chamfer_l1) and m.fscore["1cm"] == 0.0


def test_threshold_keys():
    assert threshold_key(0.01) == "1cm" and threshold_key(0.005) == "0.5cm"


def test_occupancy_iou_same_and_resampled():
    occ = np.zeros((10, 10, 10), bool)
    occ[2:5, 2:5, 2:5] = True
    a = OccupancyGrid(occ, np.zeros(3), 0.1)
    b = OccupancyGrid(occ.copy(), np.zeros(3), 0.1)
    assert grid_iou(a, b).iou == 1.0
    b2 = OccupancyGrid(np.roll(occ, 1, axis=0), np.zeros(3), 0.1)
    # 3x3x3 block shifted by one voxel: overlap 18 of union 36
    assert grid_iou(a, b2).iou == pytest.approx(18 / 36)
    # a finer reference (0.05 m) of the same solid resamples to the same coarse voxels
    fine = np.zeros((20, 20, 20), bool)
    fine[4:10, 4:10, 4:10] = True
    assert grid_iou(a, OccupancyGrid(fine, np.zeros(3), 0.05)).iou == 1.0
    # coarser reference (0.2 m): each coarse voxel covers 8 fine ones
    coarse = np.zeros((5, 5, 5), bool)
    coarse[1:3, 1:3, 1:3] = True
    m = grid_iou(a, OccupancyGrid(coarse, np.zeros(3), 0.2))
    assert m.n_ref == 64 and m.iou == pytest.approx(27 / 64)


def test_surface_iou_of_voxelised_samples(toy_mesh):
    gt = sample_surface(toy_mesh, 0.003)
    like = OccupancyGrid(np.zeros((30, 30, 10), bool), np.array([-0.4, -0.6, -0.05]), 0.04)
    like.occupied = points_to_grid(gt, like)
    assert surface_iou(like, gt).iou == 1.0
    emptied = OccupancyGrid(np.zeros_like(like.occupied), like.origin, like.voxel_size)
    assert surface_iou(emptied, gt).recall == 0.0


def test_iou_inside_a_region_of_interest():
    occ = np.zeros((10, 10, 10), bool)
    occ[2:5, 2:5, 2:5] = True
    a = OccupancyGrid(occ, np.zeros(3), 0.1)
    extra = occ.copy()
    extra[7:9, 7:9, 7:9] = True  # false positives outside the ROI are not counted
    b = OccupancyGrid(extra, np.zeros(3), 0.1)
    assert grid_iou(b, a).iou < 1.0
    assert grid_iou(b, a, (0, 0, 0), (0.6, 0.6, 0.6)).iou == 1.0


def test_surface_tree_gives_exact_distances():
    """The sliding-midpoint tree returns the same nearest distances as a default k-d tree,
    also for queries far off the surface."""
    from scipy.spatial import cKDTree

    from sonar_mast3r.eval.metrics import surface_tree

    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, (50_000, 2))
    plane = np.c_[xy, 0.002 * np.sin(20 * xy[:, 0])]
    q = np.c_[rng.uniform(-0.6, 0.6, (2000, 2)), rng.uniform(-0.3, 0.3, 2000)]
    d_ref = cKDTree(plane).query(q)[0]
    np.testing.assert_array_equal(surface_tree(plane).query(q)[0], d_ref)


def test_distance_stats_and_fscore_on_a_hand_computed_case():
    """Two reconstructed points against four GT samples, two of them observed: every figure
    follows from the definitions (precision over points, recall over observed samples,
    F = 2PR / (P + R) from the observed recall, RMSE and p90 of the distances)."""
    from sonar_mast3r.eval.metrics import DistanceStats

    s = DistanceStats.of(np.array([0.0, 3.0, 4.0]))
    assert (s.mean, s.median, s.count) == (pytest.approx(7 / 3), 3.0, 3)
    assert s.rmse == pytest.approx(np.sqrt(25 / 3)) and s.p90 == pytest.approx(3.8)
    gt = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0], [6, 0, 0]], dtype=float)
    seen = np.array([True, True, False, False])
    rec = np.array([[0, 0, 0.005], [1, 0, 0.03]])
    m = surface_metrics(rec, gt, (0.01, 0.05), observed=seen)
    assert m.accuracy.mean == pytest.approx(0.0175)
    assert m.accuracy.rmse == pytest.approx(np.sqrt((0.005**2 + 0.03**2) / 2))
    assert m.completeness.mean == pytest.approx(0.0175) and m.n_gt_samples == 2
    assert m.precision == {"1cm": 0.5, "5cm": 1.0}
    assert m.recall == {"1cm": 0.5, "5cm": 1.0}
    assert m.recall_whole == {"1cm": 0.25, "5cm": 0.5}
    assert m.fscore == {"1cm": pytest.approx(0.5), "5cm": pytest.approx(1.0)}
    assert m.chamfer_l1 == pytest.approx(0.0175)
