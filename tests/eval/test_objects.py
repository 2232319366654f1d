from __future__ import annotations

import numpy as np
import pytest

from sonar_mast3r.eval.objects import ObjectSizeConfig, size_table
from tests.eval.conftest import noisy_samples


def test_sizes_of_exact_points(toy_gt, toy_mesh):
    pts = noisy_samples(toy_mesh, 120_000, 0.0005)
    table = size_table(pts, toy_gt.objects)
    rows = {r.name: r for r in table.rows}
    assert rows["box"].measured == pytest.approx(0.30, rel=0.02)
    assert rows["cylinder"].measured == pytest.approx(0.06, rel=0.05)
    assert table.mean_abs_rel_error < 0.03
    assert abs(table.scale_bias) < 0.03


def test_scaled_reconstruction_shows_bias(toy_gt, toy_mesh):
    pts = noisy_samples(toy_mesh, 120_000, 0.001)
    # shrink every object about its own centre by 20 %: the paper's "biased small" case
    out = pts.copy()
    for o in toy_gt.objects:
        m = np.all(np.abs((pts - o.center) @ o.rotation) <= 0.5 * o.extents + 0.005, axis=1)
        m &= pts[:, 2] > 0.005
        out[m] = o.center + 0.8 * (pts[m] - o.center)
    table = size_table(out, toy_gt.objects)
    assert table.scale_bias == pytest.approx(-0.2, abs=0.05)
    assert table.mean_abs_rel_error == pytest.approx(0.2, abs=0.05)


def test_outliers_and_floor_do_not_inflate_sizes(toy_gt, toy_mesh):
    pts = noisy_samples(toy_mesh, 120_000, 0.001)
    rng = np.random.default_rng(0)
    box = toy_gt.objects[0]
    # 40 isolated outliers scattered in the inflated box
    stray = box.center + (rng.uniform(-0.5, 0.5, (40, 3)) * (box.extents + 0.1)) @ box.rotation.T
    table = size_table(np.vstack([pts, stray]), toy_gt.objects)
    assert table.rows[0].measured == pytest.approx(0.30, rel=0.02)


def test_not_detected_when_too_few_points(toy_gt):
    table = size_table(np.array([[5.0, 5.0, 5.0]]), toy_gt.objects, ObjectSizeConfig())
    assert [r.detected for r in table.rows] == [False, False]
    assert np.isnan(table.mean_abs_rel_error)
    d = table.to_dict()
    assert d["n_detected"] == 0 and d["objects"][0]["measured"] is None
