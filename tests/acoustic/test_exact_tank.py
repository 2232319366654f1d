"""Exact mode on the real tank recording: physical sanity of the reconstruction.

The tank is a 2.1 m diameter cylinder with a gravel floor near z = -0.2 .. -0.3 m (world
frame of the poses). We check that the carved grid shows a horizontal-ish floor plane and a
circular wall of about that diameter.
"""

from __future__ import annotations

import numpy as np
import pytest

from sonar_mast3r.acoustic.carve import CarveConfig


def fit_circle(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares circle through 2-D points (N, 2)."""
    A = np.c_[2 * p, np.ones(len(p))]
    s, *_ = np.linalg.lstsq(A, (p**2).sum(1), rcond=None)
    return s[:2], float(np.sqrt(s[2] + s[:2] @ s[:2]))


def wall_circle(grid, z_lo=0.05, z_hi=0.35):
    """Circle fitted (with trimming) to occupied voxel centres in a horizontal slab."""
    c = grid.occupied_centers()
    pts = c[(c[:, 2] > z_lo) & (c[:, 2] < z_hi)][:, :2]
    centre, radius = np.array([0.6, 0.0]), 1.05
    for it in range(6):
        d = np.hypot(*(pts - centre).T)
        keep = np.abs(d - radius) < (0.3 if it == 0 else 0.12)
        centre, radius = fit_circle(pts[keep])
    resid = np.hypot(*(pts[keep] - centre).T) - radius
    return centre, radius, float(resid.std()), float(keep.mean())


def floor_plane(grid, centre, radius):
    """Plane fitted (trimmed) to the floor: occupied voxels with free space above them,
    below z = 0 and inside the wall. Returns (z at the tank centre, tilt deg, inlier frac)."""
    occ = grid.occupied
    top = np.zeros_like(occ)
    top[:, :, :-1] = occ[:, :, :-1] & ~occ[:, :, 1:]
    p = grid.centers(np.argwhere(top))
    p = p[(p[:, 2] < 0.0) & (np.hypot(*(p[:, :2] - centre).T) < radius - 0.25)]
    v = grid.voxel_size
    coef = np.array([0.0, 0.0, np.median(p[:, 2])])
    for _ in range(5):
        m = np.abs(p[:, 2] - (p[:, :2] @ coef[:2] + coef[2])) < 1.5 * v
        A = np.c_[p[m][:, :2], np.ones(m.sum())]
        coef, *_ = np.linalg.lstsq(A, p[m][:, 2], rcond=None)
    n = np.array([-coef[0], -coef[1], 1.0])
    tilt = float(np.degrees(np.arccos(1.0 / np.linalg.norm(n))))
    return float(coef[2] + coef[:2] @ centre), tilt, float(m.mean())


@pytest.fixture(scope="module")
def exact_result(tank_exact_frames):
    cfg = CarveConfig.for_dataset_metadata(tank_exact_frames.metadata, voxel_size=0.05)
    return cfg.setup().carve(tank_exact_frames.acoustic)


def test_exact_gate_uses_rotation(exact_result, oasis_tank):
    from sonar_mast3r.acoustic.carve import select_frames
    from sonar_mast3r.io.safe_pickle import load_plain_pickle

    poses = np.asarray(load_plain_pickle(oasis_tank / "son_poses.pkl"), dtype=np.float64)
    # the rotation gate keeps 807 frames where the published translation gate keeps 655
    assert len(select_frames(poses, 0.01, np.radians(2.0))) == 807
    assert len(select_frames(poses, 0.01)) == 655
    # the fixture loads every other kept frame; the gate keeps (almost) all of them again
    assert exact_result.frames_total == 404
    assert 400 <= exact_result.frames_used <= 404
    assert exact_result.mode == "exact"


def test_tank_wall_is_a_circle_of_the_tank_diameter(exact_result):
    centre, radius, rms, inliers = wall_circle(exact_result.grid)
    assert 0.95 < radius < 1.2, radius  # tank: 2.1 m diameter
    assert rms < 0.08, rms
    assert inliers > 0.4
    assert np.hypot(*(centre - [0.65, 0.0])) < 0.2


def test_floor_is_a_plane_near_minus_0_2(exact_result):
    centre, radius, *_ = wall_circle(exact_result.grid)
    z, tilt, inliers = floor_plane(exact_result.grid, centre, radius)
    assert -0.35 < z < -0.1, z
    assert tilt < 15.0, tilt
    assert inliers > 0.6, inliers


def test_exact_observes_each_voxel_once_per_frame(exact_result):
    g = exact_result.grid
    assert g.obs_count.max() <= exact_result.frames_used
    assert np.all(g.occ_count <= g.obs_count)
    ratio = g.occ_count / np.maximum(g.obs_count, 1)
    np.testing.assert_array_equal(g.occupied, (g.obs_count > 0) & (ratio > 0.5))
