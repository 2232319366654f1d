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


def _box_truth(name: str, extents, centre=(0.0, 0.0, 0.0)):
    """An axis-aligned box object whose size is its longest extent (the first one here)."""
    from sonar_mast3r.io.dataset import ObjectTruth

    ext = np.asarray(extents, dtype=float)
    return ObjectTruth(
        name, float(ext[0]), "obb_max_extent", np.asarray(centre, float), np.eye(3), ext
    )


def _surface_points(ground, n_ground: int, obj_mesh, n_obj: int = 60_000) -> np.ndarray:
    """Area samples of a floor mesh and an object mesh, stacked (fixed seeds)."""
    import trimesh

    return np.vstack(
        [
            trimesh.sample.sample_surface(ground, n_ground, seed=1)[0],
            trimesh.sample.sample_surface(obj_mesh, n_obj, seed=2)[0],
        ]
    )


def test_bumpy_floor_is_removed_with_its_heightfield():
    """A gravel-like floor rising 2 cm around a brick: the plane rule (z < 1 cm) counts the
    floor as brick; the true heightfield gives the brick's length."""
    import trimesh

    from sonar_mast3r.io.dataset import FloorHeightfield

    xs = ys = np.linspace(-0.4, 0.4, 161)
    X, Y = np.meshgrid(xs, ys)
    h = 0.012 + 0.008 * np.sin(X * 40) * np.cos(Y * 33)  # 4-20 mm, everywhere above 1 cm
    floor = FloorHeightfield(xs, ys, h)
    v = np.c_[X.ravel(), Y.ravel(), h.ravel()]
    i = np.arange(160)[:, None] * 161 + np.arange(160)[None, :]
    f = np.r_[
        np.c_[i.ravel(), i.ravel() + 1, i.ravel() + 161],
        np.c_[i.ravel() + 1, i.ravel() + 162, i.ravel() + 161],
    ]
    ground = trimesh.Trimesh(v, f, process=False)
    brick = trimesh.creation.box(extents=(0.20, 0.10, 0.06))
    brick.apply_translation((0.0, 0.0, 0.02 + 0.03))  # resting on the highest point under it
    rng = np.random.default_rng(0)
    pts = _surface_points(ground, 200_000, brick) + rng.normal(0, 0.0005, (260_000, 3))
    obj = _box_truth("brick", (0.20, 0.10, 0.06), (0, 0, 0.05))
    fixed = ObjectSizeConfig(floor_noise_k=0.0)  # the spec's fixed 1 cm clearance
    plane = size_table(pts, [obj], fixed).rows[0]
    true_floor = size_table(pts, [obj], fixed, floor=floor).rows[0]
    assert plane.rel_error > 0.3  # floor within the 5 cm margin counted: 0.30 m
    assert true_floor.measured == pytest.approx(0.20, rel=0.02)
    # the adaptive clearance reads the floor's rise from the ring around the box
    adaptive = size_table(pts, [obj]).rows[0]
    assert adaptive.clearance > 0.02
    assert adaptive.measured == pytest.approx(0.20, rel=0.03)
    assert size_table(pts, [obj], floor=floor).rows[0].measured == pytest.approx(0.20, rel=0.02)


def test_noisy_floor_raises_the_clearance():
    """Depth noise of 1 cm (a camera looking down) scatters the floor of the 5 cm margin above
    the fixed 1 cm clearance; the clearance read from the ring around the box keeps the size."""
    import trimesh

    ground = trimesh.Trimesh(
        [[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], [[0, 1, 2], [0, 2, 3]]
    )
    box = trimesh.creation.box(extents=(0.30, 0.12, 0.08))
    box.apply_translation((0.0, 0.0, 0.04))
    pts = _surface_points(ground, 300_000, box)
    pts = pts[pts[:, 2] > -1e-9]  # no underside: a camera sees what faces it
    rng = np.random.default_rng(3)
    pts[:, 2] += rng.normal(0.0, 0.01, len(pts))
    obj = _box_truth("box", (0.30, 0.12, 0.08), (0, 0, 0.04))
    fixed = size_table(pts, [obj], ObjectSizeConfig(floor_noise_k=0.0)).rows[0]
    table = size_table(pts, [obj])
    row = table.rows[0]
    assert fixed.rel_error > 0.25  # the inflated box: 0.40 m
    assert row.floor_sigma == pytest.approx(0.01, rel=0.1)
    assert row.clearance == pytest.approx(0.03, abs=0.004)
    assert row.measured == pytest.approx(0.30, rel=0.03)
    d = table.to_dict()["objects"][0]
    assert d["clearance"] == row.clearance and d["floor_sigma"] == row.floor_sigma


def test_clearance_never_removes_the_object():
    from sonar_mast3r.eval.objects import floor_clearance

    flat = _box_truth("net", (0.36, 0.33, 0.03))
    cfg = ObjectSizeConfig()
    assert floor_clearance(flat, cfg, (0.0, 0.05, 1000)) == pytest.approx(0.015)
    assert floor_clearance(flat, cfg, (0.0, 0.001, 1000)) == pytest.approx(0.01)
    assert floor_clearance(flat, cfg, None) == pytest.approx(0.01)
    # the cap never lowers the spec's 1 cm on an object thinner than 2 cm
    thin = _box_truth("sheet", (0.3, 0.2, 0.012))
    assert floor_clearance(thin, cfg, (0.0, 0.05, 1000)) == pytest.approx(0.01)
    assert floor_clearance(flat, ObjectSizeConfig(floor_noise_k=0), (0.0, 0.05, 1000)) == 0.01
