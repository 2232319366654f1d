"""Carving on synthetic sonar frames of an analytic scene (a floor plane), config, gating and
bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sonar_mast3r.acoustic.carve import (
    CarveConfig,
    carve,
    grid_from_extent,
    select_frames,
)
from sonar_mast3r.acoustic.geometry import (
    cartesian_to_polar,
    oasis_cart2pol_index,
    oasis_pol2cart_maps,
    polar_to_cartesian,
)
from sonar_mast3r.acoustic.preprocess import PreprocessConfig, row_thresholds, zscore_threshold
from sonar_mast3r.errors import ConfigError, DatasetError, PoseError
from sonar_mast3r.io.dataset import AcousticPass
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry

GEOM = SonarGeometry(n_ranges=200, n_beams=128, max_range=2.0)
FLOOR_Z = -0.3


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def floor_ping(T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Polar uint8 ping of a sonar at T_WS above the plane z = FLOOR_Z (first return only)."""
    az = GEOM.beam_angles()
    el = np.linspace(-GEOM.elevation_aperture / 2, GEOM.elevation_aperture / 2, 41)
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1) @ T[:3, :3].T
    with np.errstate(divide="ignore"):
        t = (FLOOR_Z - T[2, 3]) / d[..., 2]
    t = np.where((d[..., 2] < 0) & (t > GEOM.min_range) & (t < GEOM.max_range), t, np.nan)
    img = rng.integers(0, 25, (GEOM.n_ranges, GEOM.n_beams)).astype(np.float64)
    bins = np.floor(t / GEOM.range_resolution)
    for b in range(GEOM.n_beams):
        rows = bins[b][np.isfinite(bins[b])].astype(int)
        img[rows, b] = 200
    return img.clip(0, 255).astype(np.uint8)


def floor_pass(n: int = 40, seed: int = 0) -> AcousticPass:
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        yaw = -1.2 + 2.4 * k / n
        T = np.eye(4)
        # boresight down-forward, rolled a little so the fan plane varies
        T[:3, :3] = rot("z", yaw) @ rot("y", math.radians(50)) @ rot("x", 0.3 * math.sin(k))
        T[:3, 3] = [0.5 * math.cos(yaw), 0.5 * math.sin(yaw), 0.5]
        frames.append(SonarFrame(floor_ping(T, rng), k * 0.1, T, k))
    return AcousticPass(GEOM, frames)


@pytest.fixture(scope="module")
def floor_result():
    cfg = CarveConfig(voxel_size=0.05, grid_origin=[-1.5, -1.5, -0.8], grid_size=[3.0, 3.0, 1.5])
    return carve(floor_pass(), cfg)


def test_exact_mode_finds_the_floor(floor_result):
    g = floor_result.grid
    z = g.centers(np.indices(g.shape).reshape(3, -1).T)[:, 2].reshape(g.shape)
    seen = g.obs_count > 5
    at_floor = seen & (np.abs(z - FLOOR_Z) < 0.03)
    assert at_floor.sum() > 500
    assert g.occupied[at_floor].mean() > 0.95
    # above the floor only the elevation smear (a few voxels) may stay occupied
    assert g.occupied[seen & (z > FLOOR_Z + 0.25)].mean() < 0.02
    assert g.occupied[seen & (z > FLOOR_Z + 0.1)].mean() < 0.3


def test_exact_counts_once_per_frame(floor_result):
    g = floor_result.grid
    assert g.obs_count.max() <= floor_result.frames_used
    assert np.all(g.occ_count <= g.obs_count)


def test_voxel_sizes_1_to_10_cm():
    ac = floor_pass(12)
    for vs in (0.01, 0.1):
        cfg = CarveConfig(voxel_size=vs, grid_origin=[0.0, -0.5, -0.5], grid_size=[1.0, 1.0, 0.5])
        res = carve(ac, cfg)
        c = res.grid.occupied_centers()
        assert len(c) > 0
        assert np.median(c[:, 2]) == pytest.approx(FLOOR_Z, abs=max(0.06, vs))


def test_grid_from_pose_reach():
    ac = floor_pass(8)
    res = carve(ac, CarveConfig(voxel_size=0.1))
    lo = res.grid.origin
    hi = lo + np.array(res.grid.shape) * 0.1
    pos = ac.poses()[:, :3, 3]
    assert np.all(lo <= pos.min(0)) and np.all(hi >= pos.max(0))
    assert np.all(hi - lo <= pos.max(0) - pos.min(0) + 2 * GEOM.max_range + 0.2)


def test_device_cpu_and_cuda_agree():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    ac = floor_pass(10)
    base = dict(voxel_size=0.05, grid_origin=[-1.5, -1.5, -0.8], grid_size=[3.0, 3.0, 1.5])
    a = carve(ac, CarveConfig(**base)).grid
    b = carve(ac, CarveConfig(**base, device="cuda")).grid
    assert (a.occupied != b.occupied).mean() < 1e-3


def test_frame_gating_translation_and_rotation():
    T = np.tile(np.eye(4), (6, 1, 1))
    T[1, :3, 3] = [0.005, 0, 0]  # too small a move
    T[2, :3, 3] = [0.02, 0, 0]  # moved
    T[3, :3, :3] = rot("z", math.radians(3))  # rotated only (pos back at 0: moved 0.02)
    T[3, :3, 3] = [0.02, 0, 0]
    T[4, :3, :3] = rot("z", math.radians(3.5))
    T[4, :3, 3] = [0.02, 0, 0]
    T[5, :3, 3] = [0.021, 0, 0]  # back to no rotation: 3 deg from frame 3
    np.testing.assert_array_equal(select_frames(T, 0.01), [0, 2])
    np.testing.assert_array_equal(select_frames(T, 0.01, math.radians(2)), [0, 2, 3, 5])


def test_published_grid_shape_convention():
    g = grid_from_extent([-0.5, -1.2, -0.5], [2.4, 2.4, 1.3], 2.0 / 398 * 10)
    assert g.shape == (48, 48, 26)
    for size in ([math.inf, 1.0, 1.0], [math.nan, 1.0, 1.0], [0.0, 1.0, 1.0]):
        with pytest.raises(ConfigError, match="must be 3 finite"):
            grid_from_extent([0.0, 0.0, 0.0], size, 0.05)
    for bad in ([math.inf, 1.0, 1.0], [0.0, math.nan, 0.0]):
        with pytest.raises(ValueError, match="finite number"):
            CarveConfig(grid_origin=bad, grid_size=[1.0, 1.0, 1.0])
        with pytest.raises(ValueError, match="finite number"):
            CarveConfig(grid_origin=[0.0, 0.0, 0.0], grid_size=bad)


def test_preprocess_integer_path_equals_float_path():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 40, (3, 120, 64)).astype(np.uint8)
    img[:, 60:63, 10:20] = 220
    img[1, 90, :] = 90
    x = torch.from_numpy(img)
    a = zscore_threshold(x)
    b = zscore_threshold(x.double())
    torch.testing.assert_close(a, b)
    assert a[:, 60:63, 10:20].all() and a[:, :10].sum() == 0
    thr, gate = row_thresholds(x)
    fast = (x.float() >= thr[..., None]) & gate[..., None]
    assert (fast != a).float().mean() < 1e-3


def test_preprocess_rows_without_returns_are_empty():
    x = torch.full((1, 50, 32), 7, dtype=torch.uint8)  # flat: std 0 everywhere
    assert not zscore_threshold(x).any()
    assert not zscore_threshold(x, PreprocessConfig(occupancy_threshold=0.5)).any()


def test_polar_cartesian_roundtrip():
    g = SonarGeometry(n_ranges=120, n_beams=96, layout="cartesian")
    polar = torch.zeros((1, 120, 96))
    polar[0, 70:74, 60:64] = 255.0  # a blob at range ~72 bins, beam ~62
    cart = polar_to_cartesian(polar, g)
    assert cart.shape[1:] == g.cartesian_shape()
    i, j = np.unravel_index(int(cart[0].argmax()), cart.shape[1:])
    az = g.beam_angles()[62]
    x = j - (g.cartesian_shape()[1] - 1) / 2
    y = g.n_ranges - i
    assert np.hypot(x, y) == pytest.approx(72.5, abs=2.5)
    assert math.atan2(x, y) == pytest.approx(az, abs=0.05)  # +y_S to the right (larger j)
    back = cartesian_to_polar(cart, g)
    assert back[0, 70:74, 60:64].mean() > 150 and back[0, :60].max() < 1


def test_oasis_maps_follow_the_published_formulas():
    g = SonarGeometry(layout="cartesian", cartesian_width=722)
    row, col = oasis_cart2pol_index(g)
    theta = (5 + 0.5) * g.azimuth_fov / 512 - g.azimuth_fov / 2
    assert row[9, 5] == 397 - np.round(10 * np.cos(theta))
    assert col[9, 5] == np.round(10 * np.sin(theta) + 361)
    mx, my = oasis_pol2cart_maps(g)
    assert mx.dtype == np.float32 and my.dtype == np.float32
    x, y = 100 - 360.5, 398 - 50
    assert my[50, 100] == np.float32(np.hypot(x, y))
    assert mx[50, 100] == np.float32(255.5 + np.arctan(x / y) * 512 / g.azimuth_fov)


# --- bad input --------------------------------------------------------------------------------


def test_bad_image_shape_is_refused():
    ac = floor_pass(3)
    ac.frames[1].image = ac.frames[1].image[:-1]
    with pytest.raises(DatasetError, match="frame 1 has shape"):
        carve(ac, CarveConfig(voxel_size=0.1))
    ac = floor_pass(3)
    for f in ac.frames:
        f.image = f.image.astype(np.float32)
    ac.frames[2].image[5, 7] = np.nan  # would blind the frame's row statistics
    with pytest.raises(DatasetError, match="frame 2 has NaN"):
        carve(ac, CarveConfig(voxel_size=0.1))


def test_bad_pose_is_refused():
    ac = floor_pass(3)
    ac.frames[2].pose = ac.frames[2].pose.copy()
    ac.frames[2].pose[0, 0] = 3.0
    with pytest.raises(PoseError, match="frame 2"):
        carve(ac, CarveConfig(voxel_size=0.1))


def test_empty_pass_is_refused():
    with pytest.raises(DatasetError, match="no sonar frames"):
        carve(AcousticPass(GEOM, []), CarveConfig())


def test_bad_configs():
    with pytest.raises(ValueError):
        CarveConfig(voxel_size=-1)
    with pytest.raises(ValueError):
        CarveConfig(mode="fast")
    with pytest.raises(ConfigError, match="whole range bins"):
        carve(floor_pass(2), CarveConfig(mode="reference", voxel_size=0.033))
    with pytest.raises(ConfigError, match="both grid_origin and grid_size"):
        carve(floor_pass(2), CarveConfig(grid_origin=[0, 0, 0]))
    with pytest.raises(ConfigError, match="cartesian"):  # reference needs Oculus fan images
        carve(floor_pass(2), CarveConfig(mode="reference", voxel_size=GEOM.range_resolution * 10))


def test_non_uniform_beam_table_is_refused():
    from dataclasses import replace

    ac = floor_pass(2)
    table = np.sort(np.random.default_rng(0).uniform(-1.1, 1.1, GEOM.n_beams))
    ac.geometry = replace(GEOM, beam_angles_table=table)
    with pytest.raises(ConfigError, match="evenly spaced"):
        carve(ac, CarveConfig(voxel_size=0.1))


def test_yaml_presets_and_bad_yaml(tmp_path):
    assert CarveConfig.preset("acoustic").voxel_size == 0.05
    assert CarveConfig.preset("acoustic_reference").mode == "reference"
    assert CarveConfig.preset("acoustic_fine").voxel_size == 0.01
    bad = tmp_path / "bad.yaml"
    bad.write_text("mode: exact\nvoxel_sise: 0.05\n")
    with pytest.raises(ConfigError, match="voxel_sise"):
        CarveConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match="not found"):
        CarveConfig.from_yaml(tmp_path / "missing.yaml")
    # a packaged preset by name, as every --config takes one
    assert CarveConfig.from_yaml("acoustic_fine") == CarveConfig.preset("acoustic_fine")
    assert CarveConfig.from_yaml("acoustic_fine.yaml").voxel_size == 0.01
