"""Marching cubes at iso 0.5 with the voxel-centre offset; PLY / OBJ / GLB export."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sonar_mast3r.acoustic.mesh import export_mesh, grid_to_mesh
from sonar_mast3r.errors import ConfigError
from sonar_mast3r.io.grid import OccupancyGrid


def box_grid() -> OccupancyGrid:
    occ = np.zeros((10, 12, 8), dtype=bool)
    occ[2:6, 3:9, 1:4] = True
    return OccupancyGrid(occ, np.array([1.0, -2.0, 0.5]), 0.1)


def test_box_mesh_on_voxel_faces():
    g = box_grid()
    mesh = grid_to_mesh(g)
    lo = g.origin + np.array([2, 3, 1]) * 0.1
    hi = g.origin + np.array([6, 9, 4]) * 0.1
    np.testing.assert_allclose(mesh.bounds, [lo, hi], atol=1e-9)
    assert mesh.is_watertight
    assert mesh.volume > 0  # outward normals
    assert mesh.volume == pytest.approx(0.4 * 0.6 * 0.3, rel=0.15)  # corners are chamfered


def test_mesh_touching_grid_border_is_closed():
    occ = np.ones((3, 3, 3), dtype=bool)
    mesh = grid_to_mesh(OccupancyGrid(occ, np.zeros(3), 1.0))
    assert mesh.is_watertight
    np.testing.assert_allclose(mesh.bounds, [[0, 0, 0], [3, 3, 3]], atol=1e-9)


def test_empty_grid_gives_empty_mesh():
    mesh = grid_to_mesh(OccupancyGrid(np.zeros((4, 4, 4), bool), np.zeros(3), 0.1))
    assert len(mesh.faces) == 0


@pytest.mark.parametrize("fmt", ["ply", "obj", "glb"])
def test_export_roundtrip(tmp_path, fmt):
    mesh = grid_to_mesh(box_grid(), smooth=(fmt == "obj"))
    path = export_mesh(mesh, tmp_path / f"m.{fmt}")
    back = trimesh.load(path, force="mesh")
    assert len(back.faces) == len(mesh.faces)
    np.testing.assert_allclose(back.bounds, mesh.bounds, atol=1e-5)


def test_unknown_format(tmp_path):
    with pytest.raises(ConfigError, match="unknown mesh format"):
        export_mesh(grid_to_mesh(box_grid()), tmp_path / "m.stl")
