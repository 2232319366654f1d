"""The dataset container every stage reads: an acoustic pass, an optical pass, calibration,
and optional ground truth. Readers live in :mod:`sonar_mast3r.io.oasis` and
:mod:`sonar_mast3r.io.native`; :func:`sonar_mast3r.io.load_dataset` picks one by folder layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.io.camera import CameraFrame, CameraModel
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.io.poses import validate_pose
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry

SIZE_DEFINITIONS = ("obb_max_extent", "diameter")


@dataclass(eq=False)
class AcousticPass:
    """Sonar frames of one trajectory (e.g. the fast, low-profile sweep)."""

    geometry: SonarGeometry
    frames: list[SonarFrame]

    def poses(self) -> np.ndarray:
        """Sonar-to-world poses, float64 (N, 4, 4)."""
        return np.stack([f.pose for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    def timestamps(self) -> np.ndarray:
        """Timestamps, float64 (N,) seconds."""
        return np.array([f.timestamp for f in self.frames], dtype=np.float64)


@dataclass(eq=False)
class OpticalPass:
    """Camera frames of one trajectory (e.g. the slow, object-centric pass)."""

    camera: CameraModel
    frames: list[CameraFrame]

    def poses(self) -> np.ndarray:
        """Camera-to-world poses (OpenCV camera frame), float64 (N, 4, 4)."""
        return np.stack([f.pose for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    def timestamps(self) -> np.ndarray:
        """Timestamps, float64 (N,) seconds."""
        return np.array([f.timestamp for f in self.frames], dtype=np.float64)


@dataclass(eq=False)
class Calibration:
    """Fixed extrinsics of the sensors on the wrist (sensor-to-wrist, float64 4x4), if known."""

    T_wrist_sonar: np.ndarray | None = None
    T_wrist_camera: np.ndarray | None = None


@dataclass(eq=False)
class ObjectTruth:
    """Ground truth of one scene object and the definition of its reported size."""

    name: str
    size: float
    """True size in metres, measured as ``size_definition`` says."""
    size_definition: str
    """``"obb_max_extent"`` (largest side of the oriented box) or ``"diameter"``."""
    center: np.ndarray
    """Oriented-box centre, world frame, (3,)."""
    rotation: np.ndarray
    """Oriented-box axes as columns, world frame, (3, 3)."""
    extents: np.ndarray
    """Full box side lengths along the three axes, (3,) metres."""
    size_axis: int | None = None
    """Box axis along which ``size`` is measured (``None``: the largest extent)."""
    mesh_path: Path | None = None

    def check(self, src: str | Path = "<ground truth>") -> None:
        """Raise :class:`DatasetError` unless the box and size can be evaluated: a known
        ``size_definition``, a positive size, finite centre and extents >= 0, a rotation that
        is a rotation (a scaled one would silently scale every measured size)."""
        name = self.name
        if self.size_definition not in SIZE_DEFINITIONS:
            raise DatasetError(
                src,
                f"object {name!r}: size_definition {self.size_definition!r} not in "
                f"{SIZE_DEFINITIONS}",
            )
        try:
            size = float(self.size)
        except (TypeError, ValueError):
            size = float("nan")
        if not (np.isfinite(size) and size > 0):
            raise DatasetError(src, f"object {name!r}: size must be positive, got {self.size!r}")
        c, e = np.asarray(self.center, float), np.asarray(self.extents, float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise DatasetError(src, f"object {name!r}: center must be 3 finite numbers")
        if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise DatasetError(src, f"object {name!r}: extents must be 3 finite numbers >= 0")
        if self.size_axis is not None and self.size_axis not in (0, 1, 2):
            raise DatasetError(
                src, f"object {name!r}: size_axis must be 0, 1, 2 or None, got {self.size_axis!r}"
            )
        R = np.asarray(self.rotation, dtype=np.float64)
        if R.shape != (3, 3):
            raise DatasetError(src, f"object {name!r}: rotation has shape {R.shape}, expected 3x3")
        T = np.eye(4)
        T[:3, :3] = R
        validate_pose(T, src, f"object {name!r}")


@dataclass(eq=False)
class FloorHeightfield:
    """The floor's true height ``z = h(x, y)`` on a regular grid (world frame, metres).

    ``xs`` (nx,) and ``ys`` (ny,) are evenly spaced, increasing grid coordinates; ``height``
    is (ny, nx). Object sizes subtract floor points against it (a gravel floor is not the
    plane ``z = 0``: its relief reaches the 1 cm floor clearance, see ``docs/evaluation.md``).
    """

    xs: np.ndarray
    ys: np.ndarray
    height: np.ndarray

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height at world ``(x, y)`` (any matching shapes); outside the grid the
        nearest edge value."""
        xs, ys, h = self.xs, self.ys, self.height
        fx = np.clip((np.asarray(x) - xs[0]) / (xs[1] - xs[0]), 0, len(xs) - 1.001)
        fy = np.clip((np.asarray(y) - ys[0]) / (ys[1] - ys[0]), 0, len(ys) - 1.001)
        ix, iy = np.floor(fx).astype(int), np.floor(fy).astype(int)
        ax, ay = fx - ix, fy - iy
        return (
            h[iy, ix] * (1 - ax) * (1 - ay)
            + h[iy, ix + 1] * ax * (1 - ay)
            + h[iy + 1, ix] * (1 - ax) * ay
            + h[iy + 1, ix + 1] * ax * ay
        )


@dataclass(eq=False)
class GroundTruth:
    """Exact scene truth (simulated datasets): meshes, objects, optional occupancy."""

    scene_mesh_path: Path | None = None
    """Mesh of the whole scene (tank, floor, objects) in the world frame."""
    objects: list[ObjectTruth] = field(default_factory=list)
    occupancy: OccupancyGrid | None = None
    sonar_poses: np.ndarray | None = None
    """True sonar-to-world poses (N, 4, 4) of the acoustic frames (the frames carry the
    *measured* ones), float64; simulated datasets only."""
    camera_poses: np.ndarray | None = None
    """True camera-to-world poses (N, 4, 4) of the optical frames, float64."""
    floor: FloorHeightfield | None = None
    """True floor heights, if the floor is not flat (simulated gravel floor)."""


@dataclass(eq=False)
class Dataset:
    """One recording (real or simulated)."""

    root: Path
    name: str
    acoustic: AcousticPass | None = None
    optical: OpticalPass | None = None
    calibration: Calibration = field(default_factory=Calibration)
    ground_truth: GroundTruth | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    """Free-form facts (format version, turbidity in NTU, simulator seed, source, ...)."""
