"""Ground truth of a simulated scene: occupancy at any voxel size, object boxes and sizes,
meshes on disk (spec section 7)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.ndimage import binary_erosion

from sonar_mast3r.io.dataset import ObjectTruth
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.sim.scene import Scene


def occupancy_grid(
    scene: Scene,
    voxel_size: float,
    roi_min=(-0.45, -0.7, -0.05),
    roi_max=(0.85, 0.7, 0.6),
    kind: str = "solid",
    samples_per_voxel_face: float = 10.0,
) -> OccupancyGrid:
    """Occupancy over the box ``[roi_min, roi_max)`` (world, metres).

    ``solid``: voxel centre inside an object mesh, below the floor surface or outside the tank
    wall, plus every voxel that holds a surface sample of an object (so thin parts such as net
    ropes survive coarse voxels). ``surface``: solid voxels with a free 6-neighbour.
    """
    if kind not in ("solid", "surface"):
        raise ValueError(f"kind must be 'solid' or 'surface', got {kind!r}")
    lo = np.asarray(roi_min, dtype=np.float64)
    hi = np.asarray(roi_max, dtype=np.float64)
    shape = np.maximum(np.ceil((hi - lo) / voxel_size).astype(int), 1)
    axes = [lo[k] + (np.arange(shape[k]) + 0.5) * voxel_size for k in range(3)]
    X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
    occ = np.zeros(shape, bool)
    if scene.floor is not None:
        h = scene.floor.sample(X.ravel(), Y.ravel()).reshape(X.shape)
        occ |= axes[2][None, None, :] < h[..., None]
    outside = np.hypot(X, Y) > scene.tank_radius
    occ |= outside[..., None]
    rng = np.random.default_rng(0)
    for obj in scene.objects:
        b = obj.mesh.bounds
        i0 = np.clip(np.floor((b[0] - lo) / voxel_size).astype(int), 0, shape)
        i1 = np.clip(np.ceil((b[1] - lo) / voxel_size).astype(int), 0, shape)
        if np.any(i1 <= i0):
            continue
        sub = np.stack(np.meshgrid(*[axes[k][i0[k] : i1[k]] for k in range(3)], indexing="ij"), -1)
        inside = obj.mesh.contains(sub.reshape(-1, 3)).reshape(sub.shape[:3])
        occ[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]] |= inside
        n = int(obj.mesh.area * samples_per_voxel_face / voxel_size**2) + 1
        pts = obj.mesh.sample(n, seed=rng)
        idx = np.floor((pts - lo) / voxel_size).astype(int)
        ok = np.all((idx >= 0) & (idx < shape), 1)
        occ[tuple(idx[ok].T)] = True
    if kind == "surface":
        occ = occ & ~binary_erosion(occ, border_value=1)
    return OccupancyGrid(occ, lo.copy(), float(voxel_size))


def object_truths(scene: Scene, mesh_dir: Path | None = None) -> list[ObjectTruth]:
    """Oriented boxes, sizes and size definitions of the scene's objects."""
    out = []
    for o in scene.objects:
        out.append(
            ObjectTruth(
                name=o.name,
                size=float(o.size),
                size_definition=o.size_definition,
                center=np.asarray(o.center, dtype=np.float64),
                rotation=np.asarray(o.rotation, dtype=np.float64),
                extents=np.asarray(o.extents, dtype=np.float64),
                size_axis=o.size_axis,
                mesh_path=(mesh_dir / f"{o.name}.ply") if mesh_dir is not None else None,
            )
        )
    return out


def write_meshes(scene: Scene, gt_dir: Path) -> tuple[Path, Path]:
    """Write ``scene.ply`` and ``objects/<name>.ply`` (binary PLY, world frame) atomically;
    returns (scene mesh path, objects folder)."""
    from sonar_mast3r.io.atomic import write_bytes

    gt_dir = Path(gt_dir)
    obj_dir = gt_dir / "objects"
    obj_dir.mkdir(parents=True, exist_ok=True)
    scene_path = gt_dir / "scene.ply"
    write_bytes(scene_path, scene.scene_mesh().export(file_type="ply"))
    for o in scene.objects:
        write_bytes(obj_dir / f"{o.name}.ply", o.mesh.export(file_type="ply"))
    return scene_path, obj_dir
