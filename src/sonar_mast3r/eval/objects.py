"""Object sizes measured on a reconstruction, the way their ground truth is defined.

Follows spec-simulator §7.3 ("Object size error") and the layout of the paper's Table II:
for each GT object, the reconstructed points inside its oriented box inflated by
``margin`` (5 cm), minus floor points, after a radius outlier filter, give a robust extent.
Floor points are those below ``h(x, y) + clearance``, where ``h`` is the true floor
height (:class:`~sonar_mast3r.io.dataset.FloorHeightfield`) when the ground truth has one,
else the plane ``floor_z``: on the simulated gravel floor the relief around an object reaches
1-2 cm, so the plane rule alone counts true floor as object (the GT surface itself measures a
brick 24 % too long that way, and exactly with the heightfield).

The clearance adapts to the map's own floor noise (:func:`floor_noise`): a reconstructed floor
scattered by sigma around the true one puts points of the 5 cm margin above any fixed 1 cm
clearance, and the trimmed range then reports the inflated box (with perfect points plus 1 cm
of depth noise a brick measures +45 % under the fixed rule). The floor points in a ring just
outside the margin (no object's box in it) give the offset ``mu`` and robust sigma of the
map's floor relative to the true floor, and the clearance becomes
``mu + floor_noise_k * sigma``, capped at ``max_clearance_frac`` of the object's box height so
that the object itself is never removed, and never below ``floor_clearance``. On a clean map
(sigma of a few mm) this is the spec's 1 cm rule; ``floor_noise_k = 0`` restores it everywhere.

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

    margin: float = Field(0.05, ge=0.0, description="OBB inflation on every side [m]")
    floor_z: float = Field(0.0, description="world height of the nominal floor [m]")
    floor_clearance: float = Field(
        0.01, ge=0.0, description="points below floor_z + this are floor [m]"
    )
    outlier_radius: float = Field(0.01, gt=0.0, description="radius of the outlier filter [m]")
    outlier_min_neighbors: int = Field(
        4, ge=1, description="neighbours (incl. itself) to keep a point"
    )
    trim: float = Field(
        0.0025, ge=0.0, lt=0.5, description="quantile trimmed at each end of an extent"
    )
    min_points: int = Field(30, ge=2, description="fewer points than this = not detected")
    slice_width: float = Field(0.02, gt=0.0, description="slice length along a cylinder's axis [m]")
    floor_noise_k: float = Field(
        3.0, ge=0.0, description="clearance = mu + k sigma of the map's floor noise (0: fixed)"
    )
    floor_ring: float = Field(
        0.10, gt=0.0, description="ring beyond the margin where floor noise is read [m]"
    )
    floor_ring_min_points: int = Field(50, ge=3, description="fewer ring points: fixed clearance")
    max_clearance_frac: float = Field(
        0.5, gt=0.0, le=1.0, description="clearance never above this fraction of the box height"
    )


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
    clearance: float | None = None
    """Height above the true floor below which points counted as floor here [m]."""
    floor_sigma: float | None = None
    """Robust sigma of the map's floor around the object [m] (None: too few ring points)."""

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


def height_above_floor(
    points: np.ndarray, cfg: ObjectSizeConfig, floor: FloorHeightfield | None = None
) -> np.ndarray:
    """Heights (N,) [m] of points (N, 3) above the floor: the true heightfield if given, else
    the plane ``floor_z``."""
    p = np.asarray(points)
    base = cfg.floor_z if floor is None else floor.sample(p[:, 0], p[:, 1])
    return p[:, 2] - base


def above_floor(
    points: np.ndarray,
    cfg: ObjectSizeConfig,
    floor: FloorHeightfield | None = None,
    clearance: float | None = None,
) -> np.ndarray:
    """Boolean mask (N,) of points at least ``clearance`` (default ``floor_clearance``) above
    the floor (:func:`height_above_floor`)."""
    c = cfg.floor_clearance if clearance is None else clearance
    return height_above_floor(points, cfg, floor) >= c


def floor_noise(
    points: np.ndarray,
    obj: ObjectTruth,
    objects: list[ObjectTruth],
    cfg: ObjectSizeConfig,
    floor: FloorHeightfield | None = None,
) -> tuple[float, float, int] | None:
    """Offset and robust sigma [m] of the map's floor around ``obj``, and the sample count.

    Reads the points (N, 3, world) in the ring between ``obj``'s box inflated by ``margin``
    and by ``margin + floor_ring``, minus every object's inflated box; residuals are heights
    above the true floor (``floor`` or the plane ``floor_z``), within +-15 cm. ``mu`` is their
    median, sigma ``1.4826 * MAD``. None when fewer than ``floor_ring_min_points`` remain.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sel = points_in_obb(p, obj, cfg.margin + cfg.floor_ring) & ~points_in_obb(p, obj, cfg.margin)
    for o in objects:
        sel[sel] = ~points_in_obb(p[sel], o, cfg.margin)
    r = height_above_floor(p[sel], cfg, floor)
    r = r[np.abs(r) < 0.15]  # other structures, not floor
    if len(r) < cfg.floor_ring_min_points:
        return None
    mu = float(np.median(r))
    return mu, float(1.4826 * np.median(np.abs(r - mu))), len(r)


def floor_clearance(
    obj: ObjectTruth, cfg: ObjectSizeConfig, noise: tuple[float, float, int] | None
) -> float:
    """The clearance [m] for ``obj``: ``mu + k sigma`` capped at ``max_clearance_frac`` of the
    box height, never below ``floor_clearance`` (see the module docstring)."""
    if noise is None or cfg.floor_noise_k <= 0:
        return float(cfg.floor_clearance)
    raised = min(noise[0] + cfg.floor_noise_k * noise[1], cfg.max_clearance_frac * obj.extents[2])
    return float(max(cfg.floor_clearance, raised))


def object_points(
    points: np.ndarray,
    obj: ObjectTruth,
    cfg: ObjectSizeConfig,
    floor: FloorHeightfield | None = None,
    clearance: float | None = None,
) -> np.ndarray:
    """The reconstructed points attributed to ``obj``, in the object's box frame (N, 3).

    ``clearance``: floor clearance [m] (default ``cfg.floor_clearance``)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    sel = points_in_obb(pts, obj, cfg.margin)
    sel[sel] = above_floor(pts[sel], cfg, floor, clearance)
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
    for obj in objects:
        obj.check()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rows = []
    for obj in objects:
        noise = floor_noise(pts, obj, objects, cfg, floor) if cfg.floor_noise_k > 0 else None
        clear = floor_clearance(obj, cfg, noise)
        sigma = None if noise is None else noise[1]
        local = object_points(pts, obj, cfg, floor, clear)
        row = ObjectSize(
            obj.name,
            float(obj.size),
            obj.size_definition,
            None,
            len(local),
            clearance=clear,
            floor_sigma=sigma,
        )
        if len(local) >= cfg.min_points:
            row.measured = m = measure_size(local, obj, cfg)
            row.abs_error = m - float(obj.size)
            row.rel_error = (m - float(obj.size)) / float(obj.size)
        rows.append(row)
    return SizeTable(rows)
