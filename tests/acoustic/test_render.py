"""Depth rendering on analytic grids (plane, box) with known answers, pinhole and fisheye."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.acoustic.render import DepthRenderer, render_depth, skip_table
from sonar_mast3r.errors import ConfigError, PoseError
from sonar_mast3r.io.camera import FisheyeCamera, PinholeCamera
from sonar_mast3r.io.grid import OccupancyGrid

V = 0.05
ORIGIN = np.array([-1.0, -1.0, -0.5])


def plane_grid() -> tuple[OccupancyGrid, float]:
    """A one-voxel slab whose top face is at z_top."""
    occ = np.zeros((40, 40, 30), dtype=bool)
    occ[:, :, 6] = True
    return OccupancyGrid(occ, ORIGIN.copy(), V), ORIGIN[2] + 7 * V


def looking_down(height: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z -> world -z
    T[:3, 3] = [0.013, -0.021, height]
    return T


PINHOLE = PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5)
FISHEYE = FisheyeCamera(64, 64, 22.0, 22.0, 31.5, 31.5, (0.05, -0.01, 0.0, 0.0))


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_plane_depth_ray_length_and_z(camera):
    grid, z_top = plane_grid()
    T = looking_down(0.62)
    h = 0.62 - z_top
    rays = camera.rays(dtype=torch.float64).numpy()
    truth = h / np.clip(rays[..., 2], 1e-9, None)
    hit = T[:3, 3] + truth[..., None] * (rays @ T[:3, :3].T)
    down = (rays[..., 2] > 0.2) & np.all(np.abs(hit[..., :2]) < 0.95, axis=-1)  # lands in grid
    assert down.sum() > 1000
    d = render_depth(grid, camera, T).numpy()
    assert d.dtype == np.float32 and d.shape == (camera.height, camera.width)
    # voxel-step sampling: the first sample inside the slab lies within one step of entry
    assert np.all(d[down] >= truth[down] - 1e-4)
    assert np.all(d[down] < truth[down] + V + 1e-4)
    assert np.allclose(d[down] / V, np.round(d[down] / V), atol=1e-3)  # t_k = k v
    sub = render_depth(grid, camera, T, subvoxel=True).numpy()
    np.testing.assert_allclose(sub[down], truth[down], atol=1e-4)
    z = render_depth(grid, camera, T, subvoxel=True, z_depth=True).numpy()
    np.testing.assert_allclose(z[down], h, atol=1e-4)


def test_box_front_face_and_misses():
    occ = np.zeros((40, 40, 30), dtype=bool)
    occ[18:22, 18:22, 10:14] = True  # box x,y in [-0.1, 0.1), z in [0.0, 0.2)
    grid = OccupancyGrid(occ, ORIGIN.copy(), V)
    T = looking_down(0.8)  # camera above the box
    d = render_depth(grid, PINHOLE, T, subvoxel=True, z_depth=True).numpy()
    rays = PINHOLE.rays(dtype=torch.float64).numpy()
    # points of each ray every 1 mm of z from the top face (z-depth 0.6) to the bottom (0.8)
    zs = np.linspace(0.6, 0.8, 201)[:, None, None, None]
    p = T[:3, 3] + zs / rays[..., 2:3] * (rays @ T[:3, :3].T)
    in_box = np.all(np.abs(p[..., :2]) < 0.1, axis=-1)
    # voxel-step sampling (one sample per 5 cm of ray) cannot miss a ray that stays in the
    # box for more than one step below the top face
    inside = in_box[0] & (in_box.sum(0) * 1e-3 / rays[..., 2] > 1.2 * V)
    outside = ~in_box.any(0)
    assert inside.sum() > 20 and outside.sum() > 100
    np.testing.assert_allclose(d[inside], 0.6, atol=1e-4)
    assert np.all(np.isnan(d[outside]))


def test_max_range_and_empty_grid():
    grid, _ = plane_grid()
    T = looking_down(0.62)
    assert np.isnan(render_depth(grid, PINHOLE, T, max_range=0.2).numpy()).all()
    empty = OccupancyGrid(np.zeros((4, 4, 4), bool), ORIGIN.copy(), V)
    assert np.isnan(render_depth(empty, PINHOLE, T).numpy()).all()


def test_max_range_must_be_a_positive_length():
    grid, _ = plane_grid()
    T = looking_down(0.62)
    unlimited = render_depth(grid, PINHOLE, T).numpy()
    np.testing.assert_array_equal(render_depth(grid, PINHOLE, T, max_range=np.inf), unlimited)
    for bad in (np.nan, 0.0, -1.0, "far"):
        with pytest.raises(ConfigError, match="max range must be a positive length"):
            render_depth(grid, PINHOLE, T, max_range=bad)


def test_batched_poses_equal_single():
    grid, _ = plane_grid()
    Ts = np.stack([looking_down(0.5), looking_down(0.7)])
    r = DepthRenderer(grid, PINHOLE)
    both = r.render(Ts).numpy()
    assert both.shape == (2, 48, 64)
    np.testing.assert_array_equal(both[1], r.render(Ts[1]).numpy())


def test_skip_table_never_jumps_over_occupied():
    rng = np.random.default_rng(3)
    occ = rng.random((20, 20, 20)) > 0.97
    s = skip_table(occ)
    assert np.all(s[occ] == 0) and np.all(s[~occ] >= 1)
    # brute force: within s voxel steps (any direction) of a free voxel there is no occupied
    # voxel centre closer than (s - 1) voxels... i.e. s <= distance - sqrt(3) + 1
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(~occ)
    free = ~occ
    assert np.all(s[free] <= np.maximum(1, dist[free] - np.sqrt(3) + 1e-9))


def test_matches_brute_force_sampling():
    rng = np.random.default_rng(0)
    occ = rng.random((30, 30, 20)) > 0.985
    grid = OccupancyGrid(occ, ORIGIN.copy(), V)
    cam = PinholeCamera(24, 16, 14.0, 14.0, 11.5, 7.5)
    T = looking_down(0.55)
    T[:3, :3] = T[:3, :3] @ np.array(
        [[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]]
    )
    d = render_depth(grid, cam, T).numpy()
    rays = cam.rays(dtype=torch.float64).numpy().reshape(-1, 3) @ T[:3, :3].T
    k = np.arange(1, 200)[:, None, None] * V
    pts = T[:3, 3] + k * rays[None]
    ijk = np.floor((pts - ORIGIN) / V).astype(int)
    ok = np.all((ijk >= 0) & (ijk < occ.shape), axis=-1)
    hit = np.zeros(ok.shape, bool)
    hit[ok] = occ[tuple(ijk[ok].T)]
    first = np.where(hit.any(0), (hit.argmax(0) + 1) * V, np.nan)
    np.testing.assert_allclose(d.reshape(-1), first, atol=1e-5)


def test_box_skip_table_never_jumps_over_occupied():
    """Random rays from random free voxels: no sample skipped by the table is occupied."""
    from sonar_mast3r.acoustic.render import box_skip_table

    rng = np.random.default_rng(5)
    occ = rng.random((24, 24, 24)) > 0.995
    s = box_skip_table(occ)
    assert np.all(s[occ] == 0) and np.all(s[~occ] >= 1)
    assert np.all(s >= skip_table(occ))  # the cube gap is never below D - sqrt(3)
    p = rng.uniform(0, 24, (20000, 3))
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.floor(p).astype(int)
    steps = s[tuple(c.T)].astype(int)
    free = steps > 0
    p, d, steps = p[free], d[free], np.minimum(steps[free], 30)
    j = np.arange(1, 30)[:, None]
    q = np.floor(p[None] + j[..., None] * d[None]).astype(int)  # (29, M, 3)
    inside = np.all((q >= 0) & (q < 24), axis=-1)
    hit = np.zeros(inside.shape, bool)
    hit[inside] = occ[tuple(q[inside].T)]
    skipped = j < steps[None]
    assert not np.any(hit & skipped)
    assert (steps > 1).mean() > 0.5  # the test exercises real skips


@pytest.mark.parametrize("cam_pos", [(-0.4, 0.2, 0.3), (-1.6, 0.1, 0.3)], ids=["in", "out"])
@pytest.mark.parametrize("density", [0.01, 0.03, 0.2])
def test_matches_plain_marching_random_grid(density, cam_pos):
    """Empty-space skipping gives exactly the plain ``t_k = k v`` march (and its refinement)."""
    rng = np.random.default_rng(int(density * 1000))
    occ = rng.random((36, 30, 24)) < density
    grid = OccupancyGrid(occ, ORIGIN.copy(), V)
    cam = PinholeCamera(40, 30, 20.0, 20.0, 19.5, 14.5)
    T = looking_down(0.3)
    T[:3, :3] = T[:3, :3] @ np.array(
        [[np.cos(0.7), 0, np.sin(0.7)], [0, 1, 0], [-np.sin(0.7), 0, np.cos(0.7)]]
    )
    T[:3, 3] = cam_pos  # inside the grid, or outside: rays enter it through the slab test
    r = DepthRenderer(grid, cam)
    d = r.render(T).numpy().reshape(-1)
    # plain march in float32 like the renderer: every sample k = 1, 2, ... tested
    rays = torch.matmul(
        torch.as_tensor(T[:3, :3]).float(), cam.rays(dtype=torch.float64).reshape(-1, 3).float().T
    ).T.numpy()
    q0 = ((T[:3, 3] - ORIGIN) / V).astype(np.float32) + np.float32(1.0)
    k = np.arange(1, 160, dtype=np.float32)[:, None, None]
    ijk = np.floor(q0 + k * rays[None]).astype(int) - 1
    ok = np.all((ijk >= 0) & (ijk < occ.shape), axis=-1)
    hit = np.zeros(ok.shape, bool)
    hit[ok] = occ[tuple(ijk[ok].T)]
    first = np.where(hit.any(0), (hit.argmax(0) + 1) * np.float32(V), np.nan)
    assert np.isfinite(first).mean() > 0.05
    np.testing.assert_array_equal(np.isnan(d), np.isnan(first))
    np.testing.assert_allclose(d, first, rtol=0, atol=1e-6)
    sub = r.render(T, subvoxel=True).numpy().reshape(-1)
    hitm = np.isfinite(d)
    assert np.all(sub[hitm] <= d[hitm] + 1e-6) and np.all(sub[hitm] > d[hitm] - V - 1e-6)


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_inside_fast_path_equals_general_path(camera):
    """One camera inside the grid takes the slab-free march; a range limit beyond the grid
    and a batch of poses take the general one: all agree exactly."""
    rng = np.random.default_rng(11)
    occ = rng.random((36, 30, 24)) < 0.04
    grid = OccupancyGrid(occ, ORIGIN.copy(), V)
    r = DepthRenderer(grid, camera)
    T = looking_down(0.3)
    T[:3, 3] = (-0.3, 0.25, 0.2)
    fast = r.render(T).numpy()
    general = r.render(T, max_range=100.0).numpy()
    batch = r.render(np.stack([T, looking_down(0.5)]))[0].numpy()
    assert 0.1 < np.isfinite(fast).mean() < 0.95
    np.testing.assert_array_equal(fast, general)
    np.testing.assert_array_equal(fast, batch)


def test_tile_cones_bound_their_rays():
    from sonar_mast3r.acoustic.render import tile_cones

    rays = FISHEYE.rays(dtype=torch.float64)
    axis, chord, tile = tile_cones(rays, 4)
    r = rays.reshape(-1, 3).float()
    np.testing.assert_allclose(axis.norm(dim=1).numpy(), 1.0, atol=1e-6)
    gap = (r - axis[tile]).norm(dim=1)
    assert torch.all(gap <= chord[tile] + 1e-6)
    assert len(axis) == 16 * 16 and float(chord.max()) < 0.3


@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"CONE_LEVELS": (16, 8, 4)},
        {"CONE_LEVELS": (8,), "COMPACT": 0.0, "COMPACT_MIN_TILES": 0},
        {"CONE_LEVELS": (4,), "COMPACT": 1.0, "MARCH_STEPS": 2},
    ],
    ids=["default", "three-levels", "compact-always", "compact-never"],
)
@pytest.mark.parametrize(
    "cam_pos", [(-0.3, 0.25, 0.2), (-0.999, 0.449, 0.5999)], ids=["mid", "edge"]
)
def test_inside_march_settings_agree(monkeypatch, settings, cam_pos):
    """The camera-inside march (cone levels, tile compaction, padding that stops a ray) gives
    the general march's depth exactly, with an image size that is no multiple of the tiles
    and rays that leave the grid (misses) next to its faces."""
    import sonar_mast3r.acoustic.render as render

    for name, value in settings.items():
        monkeypatch.setattr(render, name, value)
    rng = np.random.default_rng(17)
    occ = rng.random((36, 30, 24)) < 0.01
    occ[:, :, 0] = True  # a floor
    grid = OccupancyGrid(occ, ORIGIN.copy(), V)
    cam = FisheyeCamera(37, 23, 9.0, 9.0, 18.0, 11.0, (0.05, -0.01, 0.0, 0.0))
    r = DepthRenderer(grid, cam)
    for angle in (0.3, 1.9):
        T = looking_down(0.3)
        T[:3, :3] = T[:3, :3] @ np.array(
            [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        )
        T[:3, 3] = cam_pos
        fast = r.render(T).numpy()
        general = r.render(T, max_range=100.0).numpy()
        assert 0.05 < np.isfinite(fast).mean() < 0.95
        np.testing.assert_array_equal(fast, general)


def test_inside_render_returns_fresh_images():
    """The inside march reuses its work buffers: a returned image must not be one of them."""
    grid, _ = plane_grid()
    r = DepthRenderer(grid, PinholeCamera(4, 3, 3.0, 3.0, 1.5, 1.0))  # a single march tile
    first = r.render(looking_down(0.5))
    kept = first.clone()
    second = r.render(looking_down(0.7))
    assert not torch.equal(second, kept)
    assert torch.equal(first, kept)


def test_ray_leaving_the_grid_on_a_voxel_plane_and_max_range_at_a_sample():
    # a free tunnel along x; the camera outside, on round numbers, so the centre ray enters
    # and leaves the grid exactly on voxel planes (it used to index beyond the padded table)
    occ = np.ones((8, 8, 8), bool)
    occ[:, 4, 4] = False
    grid = OccupancyGrid(occ, np.zeros(3), 0.25)
    cam = PinholeCamera(5, 5, 4.0, 4.0, 2.0, 2.0)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # camera z = world +x
    for x0 in (-1.0, -1.1):
        T[:3, 3] = [x0, 1.125, 1.125]
        d = render_depth(grid, cam, T).numpy()
        assert np.isnan(d[2, 2]) and np.isfinite(d).sum() == 24  # the tunnel, and the rest
    # a hit exactly at max_range is kept (0.3 / 0.1 is 2.9999999999999996 in float64)
    slab = np.zeros((10, 10, 10), bool)
    slab[:, :, 2] = True
    g = OccupancyGrid(slab, np.zeros(3), 0.1)
    down = np.eye(4)
    down[:3, :3] = np.diag([1.0, -1.0, -1.0])
    down[:3, 3] = [0.55, 0.55, 0.55]
    assert render_depth(g, cam, down, max_range=0.3).numpy()[2, 2] == pytest.approx(0.3)
    assert np.isnan(render_depth(g, cam, down, max_range=0.29).numpy()[2, 2])
    down[0, 3] = np.nan
    with pytest.raises(PoseError, match="NaN"):
        render_depth(g, cam, down)


@pytest.mark.parametrize("offset", [1.0e4, 5.0e6])  # km offsets, and a UTM northing
def test_far_from_the_world_origin_renders_alike(offset):
    """World coordinates of a survey datum: the same depths as near the origin, on the voxel
    lattice, sub-voxel and on the ratio surface."""
    from sonar_mast3r.acoustic.surface import RatioSurfaceRenderer

    slab, _ = plane_grid()
    obs = np.full(slab.shape, 10, np.int32)  # counts, which the ratio surface needs
    grid = OccupancyGrid(slab.occupied, slab.origin, V, obs, 10 * slab.occupied.astype(np.int32))
    T = looking_down(0.62)
    off = np.array([offset, -offset, offset])
    far_grid = OccupancyGrid(grid.occupied, grid.origin + off, V, grid.obs_count, grid.occ_count)
    T_far = T.copy()
    T_far[:3, 3] += off
    for sub in (False, True):
        near = render_depth(grid, PINHOLE, T, subvoxel=sub).numpy()
        far = render_depth(far_grid, PINHOLE, T_far, subvoxel=sub).numpy()
        np.testing.assert_allclose(far, near, atol=1e-4)
    near = RatioSurfaceRenderer(grid, PINHOLE).render(T).numpy()
    far = RatioSurfaceRenderer(far_grid, PINHOLE).render(T_far).numpy()
    assert np.isfinite(near).mean() > 0.5
    np.testing.assert_allclose(far, near, atol=1e-4)
