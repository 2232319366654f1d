"""Reference mode on the real tank recording against our run of the published OASIS code.

The expected figures come from running the public ``chaos-whoi/oasis_iros`` carving
(``SonarVoxelGrid.update_voxel_grid`` loop, commit 7230cca, OpenCV 5.1, numpy 2.4) on
``shared/data/oasis_tank``; our reference mode reproduced its obs/occ arrays exactly, on the
first 240 files (below) and on the whole recording (655 of 1223 frames used, 15710 occupied
voxels, obs total 3307408, occ total 1285485; too slow for the test budget, see
``docs/acoustic.md``).
"""

from __future__ import annotations

import numpy as np
import pytest

from sonar_mast3r.acoustic.carve import CarveConfig, select_frames
from sonar_mast3r.acoustic.reference import oasis_template


@pytest.fixture(scope="module")
def reference_result(tank_head):
    cfg = CarveConfig.for_dataset_metadata(tank_head.metadata, mode="reference")
    return cfg.setup().carve(tank_head.acoustic)


def test_published_grid(reference_result):
    g = reference_result.grid
    assert g.shape == (48, 48, 26)
    np.testing.assert_allclose(g.origin, [-0.5, -1.2, -0.5])
    assert g.voxel_size == pytest.approx(2.0 / 398 * 10, abs=1e-15)


def test_frames_used_match_published_gate(reference_result, tank_head):
    assert reference_result.frames_total == 240
    assert reference_result.frames_used == 126
    poses = tank_head.acoustic.poses()
    np.testing.assert_array_equal(reference_result.used_indices, select_frames(poses, 0.01))


def test_counts_match_published_run(reference_result):
    g = reference_result.grid
    obs, occ = g.obs_count.astype(np.int64), g.occ_count.astype(np.int64)
    assert int(obs.sum()) == 868847
    assert int(occ.sum()) == 314647
    assert int((obs > 0).sum()) == 38288
    assert int(obs.max()) == 90
    # per-voxel checksums of the published arrays (a single misplaced count changes them)
    a, b, c = np.indices(obs.shape)
    w = (a * 7 + b * 13 + c * 29) % 101
    assert int((obs * w).sum()) == 43435893
    assert int((occ * w).sum()) == 15743101


def test_occupied_set_matches_published_run(reference_result):
    occ = reference_result.grid.occupied
    assert int(occ.sum()) == 11306
    assert int((np.argwhere(occ) @ np.array([1, 100, 10000])).sum()) == 997713169


def test_template_has_published_size(tank_head):
    g = tank_head.acoustic.geometry
    tpl = oasis_template(g, g.range_resolution * 10, 10)
    assert tpl.shape == (15549, 3)
    r = np.linalg.norm(tpl, axis=1)
    assert r.min() > 0.1 and r.max() < 0.05025125628140704 * 39
