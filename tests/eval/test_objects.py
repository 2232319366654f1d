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


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_rotation_columns_are_the_box_axes():
    """A thin 40 cm rod yawed 45 deg: its box (rotation columns = box axes in the world)
    holds the rod's ends and not points along the mirrored yaw; the size is the rod's length
    (a transposed rotation selects only the rod's middle: about 0.04 + 2 x 5 cm)."""
    import trimesh

    from sonar_mast3r.eval.objects import points_in_obb
    from sonar_mast3r.io.dataset import ObjectTruth

    R, c = _rot_z(45.0), np.array([0.0, 0.0, 0.2])
    rod = ObjectTruth("rod", 0.40, "obb_max_extent", c, R, np.array([0.40, 0.04, 0.04]))
    along = c + R @ np.array([0.19, 0.0, 0.0])
    mirrored = c + R.T @ np.array([0.19, 0.0, 0.0])
    assert points_in_obb(np.stack([along, mirrored]), rod, 0.0).tolist() == [True, False]
    mesh = trimesh.creation.box(extents=(0.40, 0.04, 0.04))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c
    mesh.apply_transform(T)
    pts = trimesh.sample.sample_surface(mesh, 40_000, seed=4)[0]
    assert size_table(pts, [rod]).rows[0].measured == pytest.approx(0.40, rel=0.02)


def test_diameter_is_the_median_over_slices():
    """A 6 cm pipe, 30 cm long, with a 2 cm long 10 cm collar: the collar widens one or two
    of the ~15 slices; the median slice width is still the pipe's 6 cm (a maximum or mean
    would report the collar)."""
    import trimesh

    from sonar_mast3r.io.dataset import ObjectTruth

    def lying(radius, length, x):
        m = trimesh.creation.cylinder(radius=radius, height=length, sections=96)
        T = np.eye(4)
        T[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # cylinder axis -> world x
        T[:3, 3] = (x, 0.0, 0.2)
        m.apply_transform(T)
        return m

    pipe, collar = lying(0.03, 0.30, 0.0), lying(0.05, 0.02, 0.05)
    pts = np.vstack(
        [
            trimesh.sample.sample_surface(pipe, 60_000, seed=5)[0],
            trimesh.sample.sample_surface(collar, 8_000, seed=6)[0],
        ]
    )
    obj = ObjectTruth(
        "pipe", 0.06, "diameter", np.array([0.0, 0.0, 0.2]), np.eye(3), np.array([0.3, 0.1, 0.1])
    )
    assert size_table(pts, [obj]).rows[0].measured == pytest.approx(0.06, rel=0.03)


def test_floor_ring_leaves_out_other_objects():
    """The floor ring of object A reaches into neighbour B's box: B's points there are not
    floor. The floor is at z = 0 +- 1 mm; B's face points (up to 12 cm high) must not enter
    the count, the offset or the sigma."""
    from sonar_mast3r.eval.objects import floor_noise

    rng = np.random.default_rng(8)
    a = _box_truth("a", (0.20, 0.10, 0.06), (0.0, 0.0, 0.03))
    b = _box_truth("b", (0.20, 0.20, 0.12), (0.33, 0.0, 0.06))
    # floor in A's ring on its -x side (x in -0.25 .. -0.15), far from B
    n = 400
    floor = np.c_[rng.uniform(-0.25, -0.151, n), rng.uniform(-0.2, 0.2, n), rng.normal(0, 1e-3, n)]
    # B's -x face at x = 0.23: inside A's ring (|x| < 0.25) and inside B's inflated box
    face = np.c_[np.full(600, 0.23), rng.uniform(-0.1, 0.1, 600), rng.uniform(0, 0.12, 600)]
    mu, sigma, count = floor_noise(np.vstack([floor, face]), a, [a, b], ObjectSizeConfig())
    assert count == n
    assert abs(mu) < 5e-4 and sigma == pytest.approx(1e-3, rel=0.2)
