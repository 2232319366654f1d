"""Renderer physics against closed forms: GT depth, sonar range/azimuth, contrast vs NTU."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import trimesh

from sonar_mast3r.sim import PRESET_NTU, SimConfig
from sonar_mast3r.sim.camera import AutoExposure, CameraRenderer
from sonar_mast3r.sim.optics import water_iop
from sonar_mast3r.sim.raycast import RayCaster
from sonar_mast3r.sim.scene import custom_scene, stream
from sonar_mast3r.sim.sonar import SonarRenderer

SMALL = SimConfig().with_updates(**{"camera.width": 96, "camera.height": 72})


def _look_down(height: float) -> np.ndarray:
    """Camera at (0, 0, height) looking straight down (OpenCV axes), x_c along world x."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    T[2, 3] = height
    return T


@pytest.mark.parametrize("backend", ["embree", "trimesh"])
def test_gt_depth_matches_plane_and_sphere(backend):
    c = np.array([0.08, -0.05, 0.1])
    R = 0.1
    plane = trimesh.creation.box(extents=(6, 6, 0.02)).apply_translation((0, 0, -0.01))
    sphere = trimesh.creation.icosphere(6, radius=R).apply_translation(c)
    scene = custom_scene([plane, sphere], ["sediment", "rock"])
    cr = CameraRenderer(scene, RayCaster(scene.meshes, backend=backend), SMALL)
    T = _look_down(0.6)
    depth = cr.gbuffer(T).gt_depth()
    d = cr.rays.reshape(-1, 3) @ T[:3, :3].T
    o = T[:3, 3]
    # closed forms: ray-sphere (nearest root) else ray-plane z = 0
    oc = o - c
    b = d @ oc
    disc = b * b - (oc @ oc - R * R)
    t_sph = np.where(disc > 0, -b - np.sqrt(np.clip(disc, 0, None)), np.inf)
    t_pl = np.where(d[:, 2] < 0, -o[2] / np.minimum(d[:, 2], -1e-9), np.inf)
    t = np.minimum(t_sph, t_pl).reshape(depth.shape)
    edge = np.abs(disc.reshape(depth.shape)) < 2e-3  # silhouette pixels: mesh vs sphere
    ok = np.isfinite(t) & ~edge
    assert np.isfinite(depth[ok]).all()
    err = np.abs(depth[ok] - t[ok])
    assert err.max() < 5e-4, err.max()  # icosphere facets: < 0.5 mm
    on_plane = ok & (t == t_pl.reshape(t.shape))
    assert np.abs(depth[on_plane] - t[on_plane]).max() < 1e-5


def test_sonar_return_at_target_range_and_azimuth():
    r0, az = 1.2, math.radians(20.0)
    radius = 0.03
    centre = np.array([r0 * math.cos(az), r0 * math.sin(az), 0.0])
    target = trimesh.creation.icosphere(4, radius=radius).apply_translation(centre)
    scene = custom_scene([target], ["steel"])
    cfg = SimConfig()
    sr = SonarRenderer(scene, RayCaster(scene.meshes), cfg)
    ping = sr.clean(np.eye(4))
    row, col = np.unravel_index(np.argmax(ping.intensity), ping.intensity.shape)
    g = sr.geometry
    assert abs(g.ranges()[row] - (r0 - radius)) < 3 * g.range_resolution
    assert abs(g.beam_angles()[col] - az) < math.radians(0.6)
    assert abs(ping.elevation[row, col]) < math.radians(2.0)
    # the 8-bit image shows it above the noise, and nothing returns before the target
    img = sr.finish(ping, stream(0, "t")).astype(float)
    assert img[row - 1 : row + 2, col - 2 : col + 3].max() > 4 * np.median(img[40:, :])
    assert ping.intensity[: row - 10].max() < 1e-3 * ping.intensity[row, col]
    # a target at -20 deg lands in the mirrored column (+y = increasing azimuth)
    T = np.eye(4)
    T[1, 1] = T[2, 2] = -1.0  # rotate the sonar 180 deg about x: the target is now at -20 deg
    row2, col2 = np.unravel_index(np.argmax(sr.clean(T).intensity), ping.intensity.shape)
    assert abs(col2 - (g.n_beams - 1 - col)) <= 1 and abs(row2 - row) <= 1


def test_contrast_falls_monotonically_with_ntu():
    """Apparent texture contrast of the 8-bit image of a gravel plane 0.6 m below the camera:
    the textured render minus the same render with flat albedo (same sensor noise draws, so
    the noise cancels and only the texture signal remains), over the mean level."""
    from sonar_mast3r.sim.scene import build_textures

    plane = trimesh.creation.box(extents=(6, 6, 0.02)).apply_translation((0, 0, -0.01))
    tex = build_textures(0, 128)
    flat = {k: np.broadcast_to(v.reshape(-1, 3).mean(0), v.shape).copy() for k, v in tex.items()}
    cfg = SMALL.with_updates(
        **{"camera.sensor.jpeg_quality": 0, "optics.backscatter_lut_grid": (16, 12)}
    )
    levels = sorted(PRESET_NTU.values())
    imgs = []
    scene = custom_scene([plane], ["sediment"], textures=tex)
    cr = CameraRenderer(scene, RayCaster(scene.meshes), cfg)
    for textures in (tex, flat):
        scene.textures = textures
        gb = cr.gbuffer(_look_down(0.6))
        imgs.append(
            [
                cr.shade(gb, n, AutoExposure(cfg), stream(0, "noise"))[0].astype(float)
                for n in levels
            ]
        )
    c = [(a - b)[8:-8, 8:-8].std() / b.mean() for a, b in zip(*imgs, strict=True)]
    assert all(x > y for x, y in itertools.pairwise(c)), c
    assert c[0] > 0.05 and c[-1] < 0.02 * c[0]


def test_iop_table_matches_spec():
    # spec section 2.3: c_G and a_G for A, D, H
    w, o = SimConfig().water, SimConfig().optics
    for ntu, a_g, c_g in ((0.5, 0.060, 0.67), (3.92, 0.172, 4.97), (12.39, 0.451, 15.60)):
        iop = water_iop(ntu, w, o)
        assert abs(iop.a[1] - a_g) < 0.005 and abs(iop.c[1] - c_g) < 0.02
