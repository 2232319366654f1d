"""Small synthetic ground truth for the evaluator tests: a floor slab and two boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from sonar_mast3r.io.dataset import GroundTruth, ObjectTruth


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def make_scene(tmp: Path) -> GroundTruth:
    """A 1 x 1 m floor (top at z = 0), a 0.30 x 0.12 x 0.08 m box yawed 30 deg, and a
    lying cylinder of diameter 0.06 m, length 0.30 m."""
    floor = trimesh.creation.box(extents=(1.0, 1.0, 0.02))
    floor.apply_translation((0.2, 0.0, -0.01))
    R = _rot_z(30)
    box = trimesh.creation.box(extents=(0.30, 0.12, 0.08))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (0.3, 0.2, 0.04)
    box.apply_transform(T)
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.30, sections=64)
    Tc = np.eye(4)
    # cylinder axis (local z) -> world x; lying on the floor
    Tc[:3, :3] = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0.0]])
    Tc[:3, 3] = (0.1, -0.25, 0.03)
    cyl.apply_transform(Tc)
    scene = trimesh.util.concatenate([floor, box, cyl])
    path = tmp / "scene.ply"
    scene.export(path)
    objects = [
        ObjectTruth(
            "box",
            0.30,
            "obb_max_extent",
            np.array([0.3, 0.2, 0.04]),
            R,
            np.array([0.30, 0.12, 0.08]),
        ),
        ObjectTruth(
            "cylinder",
            0.06,
            "diameter",
            np.array([0.1, -0.25, 0.03]),
            np.eye(3),
            np.array([0.30, 0.06, 0.06]),
        ),
    ]
    return GroundTruth(scene_mesh_path=path, objects=objects)


@pytest.fixture(scope="session")
def toy_gt(tmp_path_factory) -> GroundTruth:
    return make_scene(tmp_path_factory.mktemp("toy_gt"))


@pytest.fixture(scope="session")
def toy_mesh(toy_gt) -> trimesh.Trimesh:
    return trimesh.load(toy_gt.scene_mesh_path, force="mesh", process=False)


def noisy_samples(mesh: trimesh.Trimesh, n: int, sigma: float, seed: int = 1) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    rng = np.random.default_rng(seed)
    return np.asarray(pts) + rng.normal(0, sigma, (n, 3))
