"""Surface meshes of occupancy grids (marching cubes) and their export (PLY / OBJ / GLB).

The occupancy is sampled at voxel centres, ``origin + (index + 0.5) * voxel`` (see
:mod:`sonar_mast3r.io.grid`), so marching cubes runs on the 0/1 field at iso level 0.5 (the
surface lies half-way between an occupied and an empty centre, i.e. on the voxel faces) and
vertex ``index`` maps to ``origin + (index + 0.5) * voxel``. The grid is padded with one empty
voxel on every side so surfaces close at the grid border. (The published OASIS script uses
iso level 0 and no +0.5, which dilates and shifts its mesh by about a voxel.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.io.atomic import write_bytes
from sonar_mast3r.io.grid import OccupancyGrid

MESH_FORMATS = ("ply", "obj", "glb")


def grid_to_mesh(grid: OccupancyGrid, *, smooth: bool = False, level: float = 0.5):
    """Marching-cubes surface of the occupied voxels, world coordinates.

    Args:
        grid: the occupancy grid.
        smooth: Gaussian-smooth the 0/1 field (sigma = 1 voxel) before meshing, which rounds
            the staircase; the iso level stays 0.5.
        level: iso level on the (smoothed) occupancy.

    Returns:
        ``trimesh.Trimesh`` (empty when nothing is occupied) with outward normals.
    """
    import trimesh
    from skimage.measure import marching_cubes

    occ = np.asarray(grid.occupied, dtype=np.float32)
    if occ.ndim != 3:
        raise ConfigError(f"occupancy must be 3-D, got shape {occ.shape}")
    if not occ.any():
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    field = np.pad(occ, 1)
    if smooth:
        from scipy.ndimage import gaussian_filter

        field = gaussian_filter(field, 1.0, mode="constant")
        if field.max() <= level:
            return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    verts, faces, _normals, _ = marching_cubes(field, level=level, allow_degenerate=False)
    # padded index i corresponds to grid index i - 1, centred at origin + (i - 1 + 0.5) v
    verts = np.asarray(grid.origin) + (verts - 0.5) * grid.voxel_size
    # skimage orders faces so normals point towards lower values (outwards of occupied)
    mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=True)
    return mesh


def export_mesh(mesh, path: str | Path) -> Path:
    """Write a mesh atomically; the format follows the suffix (.ply, .obj, .glb)."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise ConfigError(f"{path}: unknown mesh format {fmt!r}; use one of {MESH_FORMATS}")
    data = mesh.export(file_type=fmt)
    write_bytes(path, data if isinstance(data, bytes) else data.encode("utf-8"))
    return path
