"""Occupancy voxel grids and their ``occupancy.npz`` file.

Voxel ``(a, b, c)`` covers ``origin + [a, a+1) * voxel_size`` on each axis; its centre is
``origin + (a + 0.5) * voxel_size`` (world frame, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.io.atomic import write_npz


@dataclass(eq=False)
class OccupancyGrid:
    """A boolean occupancy grid with optional per-voxel observation counts."""

    occupied: np.ndarray
    """bool (X, Y, Z)."""
    origin: np.ndarray
    """World coordinates of the grid's minimum corner, float64 (3,)."""
    voxel_size: float
    obs_count: np.ndarray | None = None
    """Times each voxel was observed, (X, Y, Z)."""
    occ_count: np.ndarray | None = None
    """Times each voxel was seen occupied, (X, Y, Z)."""

    def __post_init__(self) -> None:
        where = "<occupancy grid>"
        shape = np.shape(self.occupied)
        if len(shape) != 3:
            raise DatasetError(where, f"'occupied' has shape {shape}, expected (X, Y, Z)")
        try:
            origin = np.asarray(self.origin, dtype=np.float64)
        except (TypeError, ValueError):
            origin = np.full(0, np.nan)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise DatasetError(where, f"origin must be 3 finite numbers, got {self.origin!r}")
        self.origin = origin
        try:
            v = float(self.voxel_size)
        except (TypeError, ValueError):
            v = math.nan
        if not (math.isfinite(v) and v > 0):
            raise DatasetError(
                where, f"voxel_size must be a positive length, got {self.voxel_size!r}"
            )
        for key in ("obs_count", "occ_count"):
            c = getattr(self, key)
            if c is not None and np.shape(c) != shape:
                raise DatasetError(where, f"{key} has shape {np.shape(c)}, 'occupied' {shape}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.occupied.shape)  # type: ignore[return-value]

    def centers(self, indices: np.ndarray) -> np.ndarray:
        """World coordinates (N, 3) of voxel centres for integer indices (N, 3)."""
        return self.origin + (np.asarray(indices) + 0.5) * self.voxel_size

    def voxel_indices(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer indices (N, 3) of the voxels holding world points (N, 3), clamped into the
        grid, and the mask (N,) of points that lie inside it."""
        idx = np.floor((np.asarray(points) - self.origin) / self.voxel_size).astype(np.int64)
        shape = np.array(self.shape)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        return np.clip(idx, 0, shape - 1), inside

    def occupied_centers(self) -> np.ndarray:
        """World coordinates (N, 3) of the centres of all occupied voxels."""
        return self.centers(np.argwhere(self.occupied))

    def save(self, path: str | Path) -> None:
        """Write ``occupancy.npz`` atomically.

        Keys: occupied, obs_count, occ_count, origin, voxel_size.
        """
        zeros = np.zeros(self.occupied.shape, dtype=np.int32)
        write_npz(
            path,
            occupied=self.occupied.astype(bool),
            obs_count=self.obs_count if self.obs_count is not None else zeros,
            occ_count=self.occ_count if self.occ_count is not None else zeros,
            origin=np.asarray(self.origin, dtype=np.float64),
            voxel_size=np.float64(self.voxel_size),
        )

    @classmethod
    def load(cls, path: str | Path) -> OccupancyGrid:
        """Read an ``occupancy.npz`` written by :meth:`save`, validating keys and shapes."""
        path = Path(path)
        if path.is_dir():
            path = path / "occupancy.npz"
        if not path.is_file():
            raise DatasetError(path, "occupancy file not found (run `sonar-mast3r acoustic` first)")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # corrupt zip, truncated file, object arrays
            raise DatasetError(path, f"cannot read occupancy archive: {exc}") from None
        missing = {"occupied", "origin", "voxel_size"} - data.keys()
        if missing:
            raise DatasetError(path, f"missing keys {sorted(missing)}")
        occ = data["occupied"]
        if occ.ndim != 3:
            raise DatasetError(path, f"'occupied' has shape {occ.shape}, expected (X, Y, Z)")
        try:
            origin = np.asarray(data["origin"], dtype=np.float64)
        except (TypeError, ValueError):
            origin = np.full(0, np.nan)  # not numbers: reported below
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise DatasetError(path, f"'origin' must be 3 finite numbers, got {data['origin']!r}")
        v = data["voxel_size"]
        voxel = float(v) if v.shape == () and v.dtype.kind in "fiu" else math.nan
        if not (np.isfinite(voxel) and voxel > 0):
            raise DatasetError(path, f"'voxel_size' must be one positive number, got {v!r}")
        counts = {}
        for key in ("obs_count", "occ_count"):
            if key in data:
                if data[key].shape != occ.shape:
                    raise DatasetError(path, f"{key!r} shape {data[key].shape} != {occ.shape}")
                counts[key] = data[key]
        obs, occ_c = counts.get("obs_count"), counts.get("occ_count")
        return cls(occ.astype(bool), origin, voxel, obs, occ_c)
