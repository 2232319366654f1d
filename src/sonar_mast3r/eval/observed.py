"""Which ground-truth surface the sensors could see (spec-simulator §7.2, "observed masks").

Completeness asks how much of the truth a reconstruction covers; a surface that neither the
camera nor the sonar ever saw (the underside of a crate bar, the tank wall behind the
workspace) cannot be covered by any method. The observed part is the union of the first hits
of the camera's pixel rays (true camera poses) and of the sonar's beam x elevation rays (true
sonar poses, within its range window), ray-cast against the GT scene mesh with Embree
(``trimesh.ray``). A GT sample is observed when a first hit lies within ``radius`` of it.

Conventions: poses are sensor-to-world (4, 4); camera rays through pixel centres; sonar rays
``(cos e cos a, cos e sin a, sin e)`` in the sonar frame (x boresight, y across the fan, z
across the elevation aperture), as the carving uses them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from sonar_mast3r.io.camera import CameraModel
from sonar_mast3r.io.sonar import SonarGeometry


def camera_rays(camera: CameraModel, stride: int = 2) -> np.ndarray:
    """Unit rays (N, 3) in the camera frame through every ``stride``-th pixel centre."""
    rays = camera.rays().numpy().astype(np.float64)
    o = stride // 2
    return rays[o::stride, o::stride].reshape(-1, 3)


def sonar_rays(geometry: SonarGeometry, beam_stride: int = 2, n_elevation: int = 16) -> np.ndarray:
    """Unit rays (N, 3) in the sonar frame: every ``beam_stride``-th beam x ``n_elevation``
    elevations spread evenly (cell centres) over the vertical aperture."""
    a = geometry.beam_angles()[beam_stride // 2 :: beam_stride]
    half = 0.5 * geometry.elevation_aperture
    e = -half + (np.arange(n_elevation) + 0.5) * (2 * half / n_elevation)
    A, E = np.meshgrid(a, e, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)


def first_hits(
    mesh,
    poses: np.ndarray,
    rays: np.ndarray,
    near: float = 0.0,
    far: float = np.inf,
) -> np.ndarray:
    """World points (M, 3) where the rays (N, 3, sensor frame) of every pose (P, 4, 4) first
    meet ``mesh``, keeping hits at a distance in ``[near, far]``."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) == 0 or len(rays) == 0:
        return np.zeros((0, 3))
    origins = np.repeat(poses[:, :3, 3], len(rays), axis=0)
    dirs = np.einsum("pij,nj->pni", poses[:, :3, :3], rays).reshape(-1, 3)
    loc, idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    if len(loc) == 0:
        return np.zeros((0, 3))
    dist = np.linalg.norm(loc - origins[idx], axis=1)
    return loc[(dist >= near) & (dist <= far)]


def observed_mask(samples: np.ndarray, hits: np.ndarray, radius: float = 0.01) -> np.ndarray:
    """(M,) True where a GT sample (M, 3) lies within ``radius`` of a first hit (K, 3)."""
    if len(hits) == 0 or len(samples) == 0:
        return np.zeros(len(samples), dtype=bool)
    d, _ = cKDTree(hits).query(samples, k=1, distance_upper_bound=radius, workers=-1)
    return np.isfinite(d)
