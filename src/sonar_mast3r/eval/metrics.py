"""Reconstruction quality against ground-truth meshes and occupancy (spec-simulator §7.3).

* Accuracy: distance from every reconstructed point to the GT surface (DTU convention).
* Completeness: distance from every GT surface sample to the reconstruction.
* Chamfer-L1: (mean accuracy + mean completeness) / 2.
* Precision / recall / F-score at thresholds τ (Tanks and Temples): precision = fraction of
  reconstructed points within τ of the GT surface, recall = fraction of GT samples within τ of
  the reconstruction, F = 2PR / (P + R).
* Occupancy IoU of a voxel grid against GT occupancy, resampled onto the evaluated grid.

Nearest-neighbour queries use :class:`scipy.spatial.cKDTree` on dense surface samples of the GT
mesh (area-uniform random samples, ``1 / spacing²`` per m², so the expected sample-to-surface
gap is about ``spacing / 2``). All coordinates are world-frame metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from sonar_mast3r.io.grid import OccupancyGrid

#: F-score thresholds in metres reported by default (1, 2, 5 cm; the spec adds 10 cm).
DEFAULT_THRESHOLDS: tuple[float, ...] = (0.01, 0.02, 0.05, 0.10)


def crop_mesh(mesh, lo: np.ndarray | None, hi: np.ndarray | None):
    """The faces of a ``trimesh.Trimesh`` whose bounding box overlaps the box ``[lo, hi]``.

    A superset of the faces that reach into the box (a large face can cross it with every
    vertex outside, as the tank wall does); callers drop the samples outside.
    """
    if lo is None or hi is None:
        return mesh
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    keep = np.all((tri.min(axis=1) <= hi) & (tri.max(axis=1) >= lo), axis=1)
    out = mesh.submesh([np.nonzero(keep)[0]], append=True, repair=False)
    return out


def sample_surface(
    mesh,
    spacing: float = 0.001,
    *,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    max_points: int = 4_000_000,
    seed: int = 0,
) -> np.ndarray:
    """Area-uniform samples of a mesh surface, optionally cropped to the box ``[lo, hi]``.

    Args:
        mesh: ``trimesh.Trimesh`` in the world frame.
        spacing: mean sample spacing in metres (density ``1 / spacing²``).
        lo, hi: (3,) corners of a region of interest; samples outside are dropped.
        max_points: upper bound on the sample count (the spacing grows to respect it).
        seed: random seed (deterministic output).

    Returns:
        float64 (N, 3) points.
    """
    import trimesh

    sub = crop_mesh(mesh, lo, hi)
    area = float(sub.area)
    if area <= 0 or len(sub.faces) == 0:
        return np.zeros((0, 3))
    n = int(min(max_points, max(1, round(area / spacing**2))))
    pts, _ = trimesh.sample.sample_surface(sub, n, seed=seed)
    pts = np.asarray(pts, dtype=np.float64)
    if lo is not None and hi is not None:
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    return pts


@dataclass
class DistanceStats:
    """Summary of a set of point-to-surface distances (metres)."""

    mean: float
    median: float
    rmse: float
    p90: float
    count: int

    @classmethod
    def of(cls, d: np.ndarray) -> DistanceStats:
        if d.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, 0)
        return cls(
            float(d.mean()),
            float(np.median(d)),
            float(np.sqrt(np.mean(d**2))),
            float(np.quantile(d, 0.9)),
            int(d.size),
        )


@dataclass
class SurfaceMetrics:
    """Accuracy / completeness / Chamfer / F-scores of one reconstruction against GT samples."""

    accuracy: DistanceStats
    completeness: DistanceStats
    chamfer_l1: float
    precision: dict[str, float] = field(default_factory=dict)
    """Threshold key (``"1cm"``) -> fraction of reconstructed points within it."""
    recall: dict[str, float] = field(default_factory=dict)
    fscore: dict[str, float] = field(default_factory=dict)
    n_points: int = 0
    n_gt_samples: int = 0
    """GT samples completeness and recall are over (the observed ones, when a mask is given)."""
    completeness_whole: DistanceStats | None = None
    """Completeness over every GT sample (observed or not): the whole-mesh variant."""
    recall_whole: dict[str, float] = field(default_factory=dict)
    n_gt_whole: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def threshold_key(tau: float) -> str:
    """``0.01 -> "1cm"``, ``0.005 -> "0.5cm"``."""
    cm = tau * 100.0
    return f"{cm:g}cm"


def surface_tree(points: np.ndarray) -> cKDTree:
    """k-d tree of surface points (N, 3) for nearest-neighbour distances.

    Built with sliding-midpoint splits (``balanced_tree=False``) instead of median splits: on
    points sampled from surfaces, median splits make thin slabs that prune poorly, and a query
    a few centimetres off the surface (acoustic fill, outliers) then visits hundreds of leaves.
    On the demo's 1.1 M GT samples that was 470 us per such query against 22 us; the distances
    are the same (exact nearest neighbours either way).
    """
    return cKDTree(np.asarray(points, dtype=np.float64), balanced_tree=False, compact_nodes=False)


def surface_metrics(
    points: np.ndarray,
    gt_samples: np.ndarray,
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
    *,
    gt_tree: cKDTree | None = None,
    observed: np.ndarray | None = None,
) -> SurfaceMetrics:
    """Compare reconstructed points (N, 3) with GT surface samples (M, 3).

    Accuracy and precision measure every point against every sample. Completeness, recall
    (and so Chamfer-L1 and F-score) are over the samples ``observed`` (M,) marks, the surface
    a sensor saw (spec-simulator §7.3: the observable part by default); the whole-mesh
    variant is reported as ``completeness_whole`` / ``recall_whole``. ``None``: all samples.
    An empty reconstruction gets NaN distances, zero precision and recall: "no reconstruction"
    is reported, not hidden.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    gt_samples = np.asarray(gt_samples, dtype=np.float64).reshape(-1, 3)
    seen = np.ones(len(gt_samples), bool) if observed is None else np.asarray(observed, bool)
    n_seen = int(seen.sum())
    if len(points) == 0 or n_seen == 0:
        nan = float("nan")
        zeros = {threshold_key(t): 0.0 for t in thresholds}
        none = DistanceStats.of(np.zeros(0))
        return SurfaceMetrics(
            none, none, nan, dict(zeros), dict(zeros), dict(zeros), len(points), n_seen,
            none, dict(zeros), len(gt_samples),
        )  # fmt: skip
    tree = gt_tree if gt_tree is not None else surface_tree(gt_samples)
    d_acc, _ = tree.query(points, k=1, workers=-1)
    d_all, _ = surface_tree(points).query(gt_samples, k=1, workers=-1)
    d_comp = d_all[seen]
    prec, rec, f, rec_all = {}, {}, {}, {}
    for t in thresholds:
        key = threshold_key(t)
        p = float(np.mean(d_acc < t))
        r = float(np.mean(d_comp < t))
        prec[key], rec[key], rec_all[key] = p, r, float(np.mean(d_all < t))
        f[key] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    acc, comp = DistanceStats.of(d_acc), DistanceStats.of(d_comp)
    return SurfaceMetrics(
        acc,
        comp,
        0.5 * (acc.mean + comp.mean),
        prec,
        rec,
        f,
        len(points),
        n_seen,
        DistanceStats.of(d_all),
        rec_all,
        len(gt_samples),
    )


def points_to_grid(points: np.ndarray, like: OccupancyGrid) -> np.ndarray:
    """Boolean occupancy (X, Y, Z) of ``like``'s lattice holding at least one of ``points``."""
    occ = np.zeros(like.shape, dtype=bool)
    if len(points) == 0:
        return occ
    idx, ok = like.voxel_indices(points)
    idx = idx[ok]
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return occ


def resample_grid(src: OccupancyGrid, like: OccupancyGrid) -> np.ndarray:
    """Occupancy of ``src`` on ``like``'s lattice: a target voxel is occupied when it contains
    the centre of an occupied ``src`` voxel (or, for a finer target, lies inside one).

    Returns bool (X, Y, Z) of ``like.shape``.
    """
    if src.voxel_size <= like.voxel_size:
        return points_to_grid(src.occupied_centers(), like)
    # coarser source: look up every target voxel centre in the source grid
    idx = np.indices(like.shape).reshape(3, -1).T
    c = like.centers(idx)
    j, ok = src.voxel_indices(c)
    out = np.zeros(len(c), dtype=bool)
    out[ok] = src.occupied[j[ok, 0], j[ok, 1], j[ok, 2]]
    return out.reshape(like.shape)


@dataclass
class OccupancyMetrics:
    """IoU of a predicted voxel grid against a reference on the predicted grid's lattice."""

    iou: float
    precision: float
    """Fraction of predicted occupied voxels that are occupied in the reference."""
    recall: float
    """Fraction of reference occupied voxels that are predicted occupied."""
    n_pred: int
    n_ref: int
    voxel_size: float

    def to_dict(self) -> dict:
        return asdict(self)


def roi_mask(like: OccupancyGrid, lo, hi) -> np.ndarray | None:
    """bool (X, Y, Z): voxels of ``like`` whose centres lie in the box ``[lo, hi]`` (or None)."""
    if lo is None or hi is None:
        return None
    axes = [like.origin[a] + (np.arange(like.shape[a]) + 0.5) * like.voxel_size for a in range(3)]
    inside = [(x >= lo[a]) & (x <= hi[a]) for a, x in enumerate(axes)]
    return inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]


def occupancy_iou(
    pred: np.ndarray, ref: np.ndarray, voxel_size: float, mask: np.ndarray | None = None
) -> OccupancyMetrics:
    """IoU of two boolean grids of the same shape (X, Y, Z), counted inside ``mask``."""
    if pred.shape != ref.shape:
        raise ValueError(f"grid shapes differ: {pred.shape} vs {ref.shape}")
    if mask is not None:
        pred, ref = pred & mask, ref & mask
    inter = int(np.count_nonzero(pred & ref))
    union = int(np.count_nonzero(pred | ref))
    n_p, n_r = int(np.count_nonzero(pred)), int(np.count_nonzero(ref))
    nan = float("nan")
    return OccupancyMetrics(
        inter / union if union else nan,
        inter / n_p if n_p else nan,
        inter / n_r if n_r else nan,
        n_p,
        n_r,
        float(voxel_size),
    )


def grid_iou(pred: OccupancyGrid, ref: OccupancyGrid, lo=None, hi=None) -> OccupancyMetrics:
    """IoU of ``pred`` against the reference grid ``ref`` resampled onto ``pred``'s lattice,
    counted over the voxels whose centres lie in ``[lo, hi]`` (default: everywhere)."""
    return occupancy_iou(
        pred.occupied, resample_grid(ref, pred), pred.voxel_size, roi_mask(pred, lo, hi)
    )


def surface_iou(pred: OccupancyGrid, gt_samples: np.ndarray, lo=None, hi=None) -> OccupancyMetrics:
    """IoU of ``pred`` against the *surface* occupancy of the GT: voxels of ``pred``'s lattice
    that contain GT surface samples (spec §7.2 "surface" variant). The samples must be dense
    relative to the voxel size (>= 10 per voxel face), as :func:`sample_surface` makes them.
    """
    return occupancy_iou(
        pred.occupied, points_to_grid(gt_samples, pred), pred.voxel_size, roi_mask(pred, lo, hi)
    )
