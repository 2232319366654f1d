"""Object sizes measured on a reconstruction, the way their ground truth is defined.

Follows spec-simulator §7.3 ("Object size error") and the layout of the paper's Table II:
for each GT object, the reconstructed points inside its oriented box inflated by
``margin`` (5 cm), minus floor points, after a radius outlier filter, give a robust extent.
Floor points are those below ``h(x, y) + floor_clearance``, where ``h`` is the true floor
height (:class:`~sonar_mast3r.io.dataset.FloorHeightfield`) when the ground truth has one,
else the plane ``floor_z``: on the simulated gravel floor the relief around an object reaches
1-2 cm, so the plane rule alone counts true floor as object (the GT surface itself measures a
brick 24 % too long that way, and exactly with the heightfield).

* ``size_definition == "obb_max_extent"``: the extent along the GT box axis ``size_axis``
  (default: the axis of the largest GT extent) — a trimmed range of the points' projections.
* ``size_definition == "diameter"``: the object is a (possibly bent) cylinder along its longest
  box axis; the points are cut in slices along that axis and, per slice, the largest trimmed
  extent across the two other axes is taken; the diameter is the median over slices.

Errors are ``measured - truth`` (metres) and ``100 (measured - truth) / truth`` (%). The mean
absolute % error and the *scale bias* (mean signed relative error: negative = reconstruction
too small, as the paper reports) summarise a table. An object with fewer than ``min_points``
points is "not detected" (ND), as in the paper's table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial import cKDTree

from sonar_mast3r.io.dataset import FloorHeightfield, ObjectTruth


class ObjectSizeConfig(BaseModel):
    """How object sizes are measured (spec-simulator §7.3 defaults)."""

    margin: float = Field(0.05, description="OBB inflation on every side [m]")
    floor_z: float = Field(0.0, description="world height of the nominal floor [m]")
    floor_clearance: float = Field(0.01, description="points below floor_z + this are floor [m]")
    outlier_radius: float = Field(0.01, description="radius of the outlier filter [m]")
    outlier_min_neighbors: int = Field(4, description="neighbours (incl. itself) to keep a point")
    trim: float = Field(0.0025, description="quantile trimmed at each end of an extent")
    min_points: int = Field(30, description="fewer points than this = not detected")
    slice_width: float = Field(0.02, description="slice length along a cylinder's axis [m]")


@dataclass
class ObjectSize:
    """One row of the size table."""

    name: str
    truth: float
    size_definition: str
    measured: float | None
    """None when not detected (too few points)."""
    n_points: int
    abs_error: float | None = None
    rel_error: float | None = None
    """Signed relative error ``(measured - truth) / truth`` (fraction, not %)."""

    @property
    def detected(self) -> bool:
        return self.measured is not None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["detected"] = self.detected
        d["pct_error"] = None if self.rel_error is None else 100.0 * self.rel_error
        return d


@dataclass
class SizeTable:
    """Per-object sizes plus their summary (the paper's Table II for one dataset)."""

    rows: list[ObjectSize] = field(default_factory=list)

    @property
    def detected(self) -> list[ObjectSize]:
        return [r for r in self.rows if r.detected]

    @property
    def mean_abs_rel_error(self) -> float:
        """Mean of |relative error| over detected objects (fraction); NaN if none."""
        d = self.detected
        return float(np.mean([abs(r.rel_error) for r in d])) if d else float("nan")

    @property
    def scale_bias(self) -> float:
        """Mean signed relative error over detected objects (fraction); < 0 = too small."""
        d = self.detected
        return float(np.mean([r.rel_error for r in d])) if d else float("nan")

    @property
    def detection_rate(self) -> float:
        return len(self.detected) / len(self.rows) if self.rows else float("nan")

    def to_dict(self) -> dict:
        return {
            "objects": [r.to_dict() for r in self.rows],
            "mean_abs_pct_error": 100.0 * self.mean_abs_rel_error,
            "scale_bias_pct": 100.0 * self.scale_bias,
            "n_detected": len(self.detected),
            "n_objects": len(self.rows),
        }


def points_in_obb(points: np.ndarray, obj: ObjectTruth, margin: float) -> np.ndarray:
    """Boolean mask (N,) of points inside the object's box inflated by ``margin`` per side."""
    local = (np.asarray(points) - obj.center) @ np.asarray(obj.rotation)
    half = 0.5 * np.asarray(obj.extents) + margin
    return np.all(np.abs(local) <= half, axis=1)


def _radius_filter(points: np.ndarray, radius: float, min_neighbors: int) -> np.ndarray:
    if len(points) == 0 or min_neighbors <= 1:
        return points
    counts = cKDTree(points).query_ball_point(points, radius, return_length=True, workers=-1)
    return points[np.asarray(counts) >= min_neighbors]


def _trimmed_extent(x: np.ndarray, trim: float) -> float:
    if x.size == 0:
        return float("nan")
    if trim <= 0:
        return float(x.max() - x.min())
    lo, hi = np.quantile(x, [trim, 1.0 - trim])
    return float(hi - lo)


def _size_axis(obj: ObjectTruth) -> int:
    return int(obj.size_axis) if obj.size_axis is not None else int(np.argmax(obj.extents))


def above_floor(
    points: np.ndarray, cfg: ObjectSizeConfig, floor: FloorHeightfield | None = None
) -> np.ndarray:
    """Boolean mask (N,) of points at least ``floor_clearance`` above the floor (the true
    heightfield if given, else the plane ``floor_z``)."""
    p = np.asarray(points)
    base = cfg.floor_z if floor is None else floor.sample(p[:, 0], p[:, 1])
    return p[:, 2] >= base + cfg.floor_clearance


def object_points(
    points: np.ndarray,
    obj: ObjectTruth,
    cfg: ObjectSizeConfig,
    floor: FloorHeightfield | None = None,
) -> np.ndarray:
    """The reconstructed points attributed to ``obj``, in the object's box frame (N, 3)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    sel = points_in_obb(pts, obj, cfg.margin)
    sel[sel] = above_floor(pts[sel], cfg, floor)
    sel_pts = _radius_filter(pts[sel], cfg.outlier_radius, cfg.outlier_min_neighbors)
    return (sel_pts - obj.center) @ np.asarray(obj.rotation)


def measure_size(local: np.ndarray, obj: ObjectTruth, cfg: ObjectSizeConfig) -> float:
    """Size of ``obj`` from its points in box coordinates (N, 3), per ``size_definition``."""
    if obj.size_definition == "diameter":
        axis = int(np.argmax(obj.extents))
        across = [a for a in range(3) if a != axis]
        s = local[:, axis]
        if s.size == 0:
            return float("nan")
        edges = np.arange(s.min(), s.max() + cfg.slice_width, cfg.slice_width)
        which = np.digitize(s, edges)
        widths = []
        min_slice = max(5, cfg.min_points // 10)
        for b in np.unique(which):
            sl = local[which == b]
            if len(sl) >= min_slice:
                widths.append(max(_trimmed_extent(sl[:, a], cfg.trim) for a in across))
        if not widths:
            return max(_trimmed_extent(local[:, a], cfg.trim) for a in across)
        return float(np.median(widths))
    if obj.size_definition != "obb_max_extent":
        raise ValueError(f"object {obj.name!r}: unknown size_definition {obj.size_definition!r}")
    return _trimmed_extent(local[:, _size_axis(obj)], cfg.trim)


def size_table(
    points: np.ndarray,
    objects: list[ObjectTruth],
    cfg: ObjectSizeConfig | None = None,
    floor: FloorHeightfield | None = None,
) -> SizeTable:
    """Measure every GT object in the reconstructed points (N, 3, world frame); ``floor``:
    the true floor heights, if known (else the plane ``cfg.floor_z``)."""
    cfg = cfg or ObjectSizeConfig()
    rows = []
    for obj in objects:
        local = object_points(points, obj, cfg, floor)
        if len(local) < cfg.min_points:
            rows.append(
                ObjectSize(obj.name, float(obj.size), obj.size_definition, None, len(local))
            )
            continue
        m = measure_size(local, obj, cfg)
        rows.append(
            ObjectSize(
                obj.name,
                float(obj.size),
                obj.size_definition,
                m,
                len(local),
                m - float(obj.size),
                (m - float(obj.size)) / float(obj.size),
            )
        )
    return SizeTable(rows)
