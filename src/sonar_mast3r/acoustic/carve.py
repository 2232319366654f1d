"""Acoustic space carving (OASIS, paper Sec. III-A): sonar frames + poses -> occupancy grid.

Every used frame votes on the voxels it sees: ``obs_count += 1`` for a voxel inside the sonar
frustum, ``occ_count += 1`` when the voxel's pixel holds a return. A voxel is occupied when
``occ_count / obs_count > 1 - false_negative_rate`` (paper Eq. 1, ``V(i_x, i_y, i_z)``).

Two modes (see ``docs/acoustic.md``):

* ``exact`` (default, :mod:`sonar_mast3r.acoustic.exact`): every voxel whose centre lies in the
  frustum counts once per frame and is looked up at its true range and azimuth in the polar
  return image dilated to the voxel's footprint; frames are gated on translation *and*
  rotation; any voxel size.
* ``reference`` (:mod:`sonar_mast3r.acoustic.reference`): the published OASIS implementation
  reproduced decision for decision (forward-projected template with its double counts,
  translation-only gating, voxel = 10 range bins).

Build a carver from a :class:`CarveConfig` (``config.setup()``) or call :func:`carve`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sonar_mast3r.acoustic.preprocess import PreprocessConfig
from sonar_mast3r.errors import ConfigError, DatasetError, validation_problems, yaml_problem
from sonar_mast3r.io.dataset import AcousticPass
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.io.poses import validate_pose
from sonar_mast3r.io.sonar import SonarGeometry
from sonar_mast3r.runtime import resolve_device

CarveMode = Literal["exact", "reference"]
Vec3 = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=3, max_length=3)
]
ACOUSTIC_PRESETS = ("acoustic", "acoustic_fine", "acoustic_reference")
"""Packaged carving presets (``sonar_mast3r/configs/<name>.yaml``)."""


class CarveConfig(BaseModel):
    """Settings of the acoustic carving; defaults follow the paper (5 cm voxels) and OASIS."""

    model_config = ConfigDict(extra="forbid")

    mode: CarveMode = "exact"
    voxel_size: float | None = Field(
        None,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="metres; None: 0.05 (exact), 10 range bins (reference)",
    )
    grid_origin: Vec3 | None = Field(None, description="world min corner, metres")
    grid_size: Vec3 | None = Field(
        None, description="extent in metres; shape = int(size / voxel + 1) as published"
    )
    min_translation: float = Field(0.01, ge=0.0, description="frame gate, metres")
    min_rotation_deg: float = Field(
        2.0, ge=0.0, description="frame gate on rotation (exact mode; reference ignores it)"
    )
    false_negative_rate: float = Field(0.5, ge=0.0, le=1.0)
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    sonar_downsample: int | None = Field(
        None, gt=0, description="reference mode: image block size (default 10 = 5.025 cm)"
    )
    footprint_scale: float = Field(
        0.5,
        ge=0.0,
        description="exact mode: a voxel reads returns within +-scale*v/2 of its centre (range "
        "and arc); 0.5 keeps the tank wall and floor as crisp as the published result",
    )
    batch_frames: int = Field(16, gt=0, description="frames carved per vectorized batch")
    device: str = "cpu"

    @property
    def occupied_ratio(self) -> float:
        """A voxel is occupied when ``occ / obs`` exceeds this (``1 - false_negative_rate``)."""
        return 1.0 - self.false_negative_rate

    def setup(self) -> Carver:
        """Build the carver this config describes."""
        return Carver(self)

    @classmethod
    def from_yaml(cls, path: str | Path) -> CarveConfig:
        """Read a YAML file, or a packaged preset by name (``acoustic``, ``acoustic_fine``,
        ``acoustic_reference``: ``sonar_mast3r/configs/acoustic*.yaml``)."""
        import yaml

        path = Path(path)
        if not path.is_file() and str(path.with_suffix("")) in ACOUSTIC_PRESETS:
            path = Path(__file__).resolve().parents[1] / "configs" / f"{path.stem}.yaml"
        if not path.is_file():
            raise ConfigError(f"{path}: acoustic config file not found (nor a packaged preset)")
        try:
            raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
            if not isinstance(raw, dict):
                raise ConfigError(f"{path}: expected a mapping, got {type(raw).__name__}")
            return cls.model_validate(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not a UTF-8 text file ({exc.reason})") from None
        except ValidationError as exc:
            raise ConfigError(
                f"{path}: invalid acoustic config: {validation_problems(exc)}"
            ) from None

    @classmethod
    def preset(cls, name: str = "acoustic", **overrides: Any) -> CarveConfig:
        """A packaged preset (``acoustic``, ``acoustic_reference``, ``acoustic_fine``)."""
        from importlib.resources import files

        ref = files("sonar_mast3r") / "configs" / f"{name}.yaml"
        if not ref.is_file():
            raise ConfigError(f"no acoustic preset named {name!r}")
        base = cls.from_yaml(Path(str(ref)))
        return base.model_copy(update=overrides) if overrides else base

    @classmethod
    def for_dataset_metadata(cls, metadata: dict[str, Any], **overrides: Any) -> CarveConfig:
        """A config with an OASIS folder's published parameters (``metadata["oasis"]``)."""
        oasis = metadata.get("oasis") or {}
        base: dict[str, Any] = {}
        if "grid_origin" in oasis and "grid_size" in oasis:
            base["grid_origin"] = list(oasis["grid_origin"])
            base["grid_size"] = list(oasis["grid_size"])
        if "min_pose_delta" in oasis:
            base["min_translation"] = float(oasis["min_pose_delta"])
        if "false_negative_rate" in oasis:
            base["false_negative_rate"] = float(oasis["false_negative_rate"])
        if "sonar_downsample" in oasis:
            base["sonar_downsample"] = int(oasis["sonar_downsample"])
        pre = {
            k: oasis[k]
            for k in ("range_window", "empty_ranges", "occupancy_threshold")
            if k in oasis
        }
        if pre:
            base["preprocess"] = PreprocessConfig(**pre)
        base.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(base)
        except ValidationError as exc:
            raise ConfigError(f"invalid acoustic config: {validation_problems(exc)}") from None


@dataclass(frozen=True)
class GridSpec:
    """Where the grid lies: min corner, voxel size and shape (X, Y, Z)."""

    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))


@dataclass(eq=False)
class CarveResult:
    """Output of a carving run."""

    grid: OccupancyGrid
    mode: CarveMode
    device: str
    frames_total: int
    frames_used: int
    used_indices: np.ndarray
    """Indices (into the pass's frame list) of the frames that were carved."""
    carve_seconds: float
    """Wall time of preprocessing + carving (no file loading)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def frames_per_second(self) -> float:
        return self.frames_used / self.carve_seconds if self.carve_seconds > 0 else float("inf")

    def stats(self) -> dict[str, Any]:
        """The ``acoustic_stats.json`` record."""
        g = self.grid
        return {
            "mode": self.mode,
            "device": self.device,
            "frames_total": self.frames_total,
            "frames_used": self.frames_used,
            "carve_seconds": round(self.carve_seconds, 6),
            "frames_per_second": round(self.frames_per_second, 3),
            "voxel_size": float(g.voxel_size),
            "grid_origin": [float(v) for v in g.origin],
            "grid_shape": list(g.shape),
            "occupied_voxels": int(g.occupied.sum()),
            "observed_voxels": int((g.obs_count > 0).sum()) if g.obs_count is not None else None,
            "obs_total": int(g.obs_count.sum()) if g.obs_count is not None else None,
            "occ_total": int(g.occ_count.sum()) if g.occ_count is not None else None,
            **self.extra,
        }


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of rotation matrices (..., 3, 3)."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def select_frames(
    poses: np.ndarray, min_translation: float, min_rotation: float | None = None
) -> np.ndarray:
    """Frame gating: indices of the frames to carve.

    Frame 0 is always used; a later frame is used when its translation moved at least
    ``min_translation`` from the last *used* frame, or (if ``min_rotation`` is given, radians)
    it rotated at least that much. ``min_rotation=None`` is the published translation-only gate.

    Args:
        poses: (N, 4, 4) sonar-to-world.

    Returns:
        int64 (M,) increasing indices.
    """
    n = len(poses)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    used = [0]
    last = poses[0]
    t = poses[:, :3, 3]
    for k in range(1, n):  # sequential by definition (depends on the last used frame)
        moved = np.linalg.norm(t[k] - last[:3, 3]) >= min_translation
        if not moved and min_rotation is not None:
            moved = rotation_angle(last[:3, :3].T @ poses[k, :3, :3]) >= min_rotation
        if moved:
            used.append(k)
            last = poses[k]
    return np.asarray(used, dtype=np.int64)


def grid_from_extent(origin: Any, size: Any, voxel_size: float) -> GridSpec:
    """The published grid convention: shape = ``int(size / voxel + 1)`` per axis."""
    o = np.asarray(origin, dtype=np.float64)
    s = np.asarray(size, dtype=np.float64)
    finite = np.all(np.isfinite(o)) and np.all(np.isfinite(s))
    if o.shape != (3,) or s.shape != (3,) or not (finite and np.all(s > 0)):
        raise ConfigError(
            f"grid origin {o.tolist()} / size {s.tolist()} must be 3 finite, size > 0"
        )
    shape = tuple(int(v) for v in (s / voxel_size + 1).astype(int))
    return GridSpec(o, float(voxel_size), shape)  # type: ignore[arg-type]


def frustum_points(geometry: SonarGeometry, n: int = 9) -> np.ndarray:
    """Sample points (M, 3) on the boundary of the sonar frustum, sonar frame (incl. origin)."""
    az = np.linspace(-geometry.azimuth_fov / 2, geometry.azimuth_fov / 2, n)
    el = np.linspace(-geometry.elevation_aperture / 2, geometry.elevation_aperture / 2, 3)
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    return np.concatenate([np.zeros((1, 3)), d * geometry.max_range, d * geometry.min_range])


def grid_from_poses(poses: np.ndarray, geometry: SonarGeometry, voxel_size: float) -> GridSpec:
    """A grid covering everything the sonar can see from ``poses`` (union of frustum boxes),
    snapped to multiples of the voxel size."""
    if len(poses) == 0:
        raise DatasetError("<acoustic pass>", "no sonar frames to size the grid from")
    pts = frustum_points(geometry, 33)
    world = np.einsum("nij,mj->nmi", poses[:, :3, :3], pts) + poses[:, None, :3, 3]
    lo = np.floor(world.reshape(-1, 3).min(0) / voxel_size) * voxel_size
    hi = world.reshape(-1, 3).max(0)
    shape = tuple(int(v) for v in np.ceil((hi - lo) / voxel_size).astype(int))
    return GridSpec(lo, float(voxel_size), shape)  # type: ignore[arg-type]


class Carver:
    """Carves :class:`AcousticPass` recordings into occupancy grids (build with
    :meth:`CarveConfig.setup`)."""

    def __init__(self, config: CarveConfig) -> None:
        self.config = config
        self.device = resolve_device(config.device)

    # -- helpers -------------------------------------------------------------------------------
    def voxel_size(self, geometry: SonarGeometry) -> float:
        """Voxel size in metres for this mode and sonar."""
        cfg = self.config
        if cfg.mode == "reference":
            return geometry.range_resolution * self.downsample(geometry)
        return cfg.voxel_size if cfg.voxel_size is not None else 0.05

    def downsample(self, geometry: SonarGeometry) -> int:
        """Reference mode: image block size (voxel = block * range resolution)."""
        cfg = self.config
        if cfg.voxel_size is not None:
            k = cfg.voxel_size / geometry.range_resolution
            if abs(k - round(k)) > 1e-6 or round(k) < 1:
                raise ConfigError(
                    f"reference mode ties the voxel to whole range bins: voxel_size "
                    f"{cfg.voxel_size} m is {k:.3f} bins of {geometry.range_resolution:.6f} m; "
                    f"use a multiple of the bin size (e.g. {10 * geometry.range_resolution!r}) "
                    "or --mode exact"
                )
            return round(k)
        return cfg.sonar_downsample or 10

    def grid_spec(self, acoustic: AcousticPass) -> GridSpec:
        """The grid to carve: from the config's origin/size, else from the poses' reach."""
        cfg = self.config
        voxel = self.voxel_size(acoustic.geometry)
        if cfg.grid_origin is not None and cfg.grid_size is not None:
            return grid_from_extent(cfg.grid_origin, cfg.grid_size, voxel)
        if (cfg.grid_origin is None) != (cfg.grid_size is None):
            raise ConfigError("give both grid_origin and grid_size, or neither")
        return grid_from_poses(acoustic.poses(), acoustic.geometry, voxel)

    def select(self, poses: np.ndarray) -> np.ndarray:
        """Indices of the frames this mode carves (see :func:`select_frames`)."""
        cfg = self.config
        rot = None if cfg.mode == "reference" else math.radians(cfg.min_rotation_deg)
        return select_frames(poses, cfg.min_translation, rot)

    # -- main entry ----------------------------------------------------------------------------
    def carve(self, acoustic: AcousticPass, *, progress: bool = False) -> CarveResult:
        """Carve all frames of ``acoustic`` (gated) into an occupancy grid."""
        if acoustic is None or not acoustic.frames:
            raise DatasetError("<acoustic pass>", "the dataset has no sonar frames to carve")
        geometry = acoustic.geometry
        expected = geometry.image_shape()
        poses = np.stack(
            [
                validate_pose(f.pose, "<acoustic pass>", f"pose of frame {f.index}")
                for f in acoustic.frames
            ]
        )
        for f in acoustic.frames:
            if f.image.shape != expected:
                raise DatasetError(
                    "<acoustic pass>",
                    f"sonar frame {f.index} has shape {f.image.shape}, expected {expected} "
                    f"({geometry.layout} layout)",
                )
            if f.image.dtype.kind == "f" and not np.isfinite(f.image).all():
                # one NaN blinds a frame's row statistics: it would vote every voxel empty
                raise DatasetError(
                    "<acoustic pass>", f"sonar frame {f.index} has NaN or infinite intensities"
                )
        used = self.select(poses)
        spec = self.grid_spec(acoustic)
        if spec.n_voxels > 400_000_000:
            raise ConfigError(
                f"grid of {spec.shape} voxels is too large; give grid_origin/grid_size or a "
                "larger voxel_size"
            )
        images = [acoustic.frames[i].image for i in used]
        if self.config.mode == "reference":
            from sonar_mast3r.acoustic.reference import ReferenceCarver as Impl
        else:
            from sonar_mast3r.acoustic.exact import ExactCarver as Impl
        impl = Impl(self.config, geometry, spec, self.device)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t0 = time.perf_counter()
        obs, occ = impl.run(images, poses[used], progress=progress)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        seconds = time.perf_counter() - t0
        obs_np = obs.cpu().numpy().astype(np.int32)
        occ_np = occ.cpu().numpy().astype(np.int32)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(obs_np > 0, occ_np / np.maximum(obs_np, 1), -1.0)
        occupied = ratio > self.config.occupied_ratio
        grid = OccupancyGrid(occupied, spec.origin.copy(), spec.voxel_size, obs_np, occ_np)
        return CarveResult(
            grid=grid,
            mode=self.config.mode,
            device=str(self.device),
            frames_total=len(acoustic.frames),
            frames_used=len(used),
            used_indices=used,
            carve_seconds=seconds,
            extra=getattr(impl, "extra", {}),
        )


def carve(
    acoustic: AcousticPass, config: CarveConfig | None = None, *, progress: bool = False
) -> CarveResult:
    """Carve an acoustic pass with ``config`` (default: exact mode, 5 cm)."""
    return (config or CarveConfig()).setup().carve(acoustic, progress=progress)
