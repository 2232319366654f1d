"""Evaluate a run against a dataset's ground truth and write ``metrics.json``.

The schema of ``metrics.json`` is documented in ``docs/evaluation.md`` (``SCHEMA`` below is its
version tag). Everything is computed in the world frame, in metres. A method without metric
scale (the optical-only baseline) is evaluated after a similarity alignment to the ground
truth (``alignment="sim3"``): Umeyama on keyframe camera positions, refined by a trimmed
symmetric similarity ICP between the points and the GT surface (``similarity_icp``).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, Field
from scipy.spatial import cKDTree

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.eval.metrics import (
    DEFAULT_THRESHOLDS,
    OccupancyMetrics,
    SurfaceMetrics,
    grid_iou,
    sample_surface,
    surface_iou,
    surface_metrics,
    surface_tree,
)
from sonar_mast3r.eval.objects import (
    ObjectSizeConfig,
    SizeTable,
    above_floor,
    points_in_obb,
    size_table,
)
from sonar_mast3r.eval.rundir import RunOutputs
from sonar_mast3r.eval.trajectory import (
    TrajectoryMetrics,
    interpolate_poses,
    trajectory_errors,
    umeyama,
)
from sonar_mast3r.io.atomic import write_json
from sonar_mast3r.io.dataset import Dataset, GroundTruth

SCHEMA = "sonar-mast3r/metrics/v1"

#: Workspace region of interest of the simulated tank (spec-simulator §7.2), metres.
WORKSPACE_LO = (-0.45, -0.7, -0.05)
WORKSPACE_HI = (0.85, 0.7, 0.6)


IcpMode = Literal["symmetric", "one-sided", "rigid"]


class EvalConfig(BaseModel):
    """How a reconstruction is scored (spec-simulator §7.3)."""

    thresholds: tuple[Annotated[float, Field(gt=0.0)], ...] = Field(
        DEFAULT_THRESHOLDS, min_length=1, description="F-score τ [m]"
    )
    surface_spacing: float = Field(
        0.0015,
        gt=0.0,
        allow_inf_nan=False,
        description="GT surface sample spacing [m] (spec: 1 mm; 1.5 mm keeps 2 CPUs fast)",
    )
    roi_lo: tuple[float, float, float] | None = Field(WORKSPACE_LO, description="ROI min [m]")
    roi_hi: tuple[float, float, float] | None = Field(WORKSPACE_HI, description="ROI max [m]")
    object_margin: float = Field(
        0.02, ge=0.0, description="GT samples within this of an object box count as 'objects' [m]"
    )
    max_points: int = Field(400_000, gt=0, description="reconstruction subsample for distances")
    objects: ObjectSizeConfig = Field(default_factory=ObjectSizeConfig)
    icp_iters: int = Field(20, ge=0, description="ICP iterations (alignment='sim3')")
    icp_points: int = Field(20_000, gt=0, description="points subsampled for the similarity ICP")
    icp_trim: float = Field(
        0.8, gt=0.0, le=1.0, description="fraction of nearest pairs kept per ICP step"
    )
    icp: IcpMode = Field(
        "symmetric",
        description="how the ICP refines the alignment (see similarity_icp): 'symmetric' "
        "(trimmed Chamfer, scale free), 'one-sided' (points to GT only: shrinks broken maps), "
        "'rigid' (the keyframe trajectory's scale kept)",
    )
    icp_gt_points: int = Field(
        100_000, gt=0, description="GT samples subsampled for the symmetric ICP's GT side"
    )
    completeness: Literal["observed", "whole"] = Field(
        "observed",
        description="completeness/recall over the GT surface the camera or the sonar saw "
        "(spec §7.3 default; needs the true poses) or over the whole mesh in the ROI",
    )
    observed_radius: float = Field(
        0.01, gt=0.0, description="a GT sample within this of a sensor's first hit is observed"
    )
    observed_camera_stride: int = Field(2, ge=1, description="camera pixels ray-cast: every k-th")
    observed_sonar_beam_stride: int = Field(2, ge=1, description="sonar beams ray-cast: every k-th")
    observed_sonar_elevations: int = Field(16, ge=1, description="elevation rays per sonar beam")
    seed: int = 0


class PreparedGroundTruth:
    """GT surface samples and their k-d tree, built once and reused for many runs."""

    def __init__(self, gt: GroundTruth, config: EvalConfig | None = None) -> None:
        import trimesh

        for obj in gt.objects:
            obj.check()
        self.gt = gt
        self.config = cfg = config or EvalConfig()
        if gt.scene_mesh_path is None:
            meshes = [o.mesh_path for o in gt.objects if o.mesh_path is not None]
            if not meshes:
                raise DatasetError(Path("."), "ground truth has no scene or object meshes")
            mesh = trimesh.util.concatenate([_load_mesh(p) for p in meshes])
        else:
            mesh = _load_mesh(gt.scene_mesh_path)
        lo = None if cfg.roi_lo is None else np.array(cfg.roi_lo)
        hi = None if cfg.roi_hi is None else np.array(cfg.roi_hi)
        self.mesh = mesh
        self.samples = sample_surface(mesh, cfg.surface_spacing, lo=lo, hi=hi, seed=cfg.seed)
        if len(self.samples) == 0:
            raise DatasetError(Path(str(gt.scene_mesh_path)), "no GT surface inside the ROI")
        self.tree = surface_tree(self.samples)
        near = np.zeros(len(self.samples), dtype=bool)
        for o in gt.objects:
            near |= points_in_obb(self.samples, o, cfg.object_margin)
        self.object_mask = near & above_floor(self.samples, cfg.objects, gt.floor)
        self.object_samples = self.samples[self.object_mask]
        self.observed: np.ndarray | None = None
        """(M,) samples a sensor saw (:meth:`observe`); None: completeness over all."""

    def observe(self, hits: np.ndarray) -> None:
        """Mark the samples within ``observed_radius`` of the sensors' first hits (K, 3)."""
        from sonar_mast3r.eval.observed import observed_mask

        self.observed = observed_mask(self.samples, hits, self.config.observed_radius)

    @property
    def object_observed(self) -> np.ndarray | None:
        return None if self.observed is None else self.observed[self.object_mask]

    def object_region(self, points: np.ndarray) -> np.ndarray:
        """The points (N, 3) near a GT object (inside a box inflated by the size margin, above
        the floor): what the "objects" accuracy is computed on."""
        cfg = self.config
        near = np.zeros(len(points), dtype=bool)
        for o in self.gt.objects:
            near |= points_in_obb(points, o, cfg.objects.margin)
        return points[near & above_floor(points, cfg.objects, self.gt.floor)]

    @classmethod
    def from_dataset(cls, dataset: Dataset, config: EvalConfig | None = None):
        """GT samples of ``dataset``; with ``completeness="observed"``, the part its camera
        and sonar saw from their true poses (where the ground truth has them)."""
        if dataset.ground_truth is None:
            raise DatasetError(dataset.root, "dataset has no ground truth (a simulated dataset?)")
        prep = cls(dataset.ground_truth, config)
        if prep.config.completeness == "observed":
            hits = sensor_hits(dataset, prep.mesh, prep.config)
            if hits is not None:
                prep.observe(hits)
        return prep


def sensor_hits(dataset: Dataset, mesh, cfg: EvalConfig) -> np.ndarray | None:
    """First hits (K, 3) of the camera and sonar rays from the true poses; None without any."""
    from sonar_mast3r.eval.observed import camera_rays, first_hits, sonar_rays

    gt = dataset.ground_truth
    parts = []
    if dataset.optical is not None and gt.camera_poses is not None:
        rays = camera_rays(dataset.optical.camera, cfg.observed_camera_stride)
        parts.append(first_hits(mesh, gt.camera_poses, rays))
    if dataset.acoustic is not None and gt.sonar_poses is not None:
        g = dataset.acoustic.geometry
        rays = sonar_rays(g, cfg.observed_sonar_beam_stride, cfg.observed_sonar_elevations)
        parts.append(first_hits(mesh, gt.sonar_poses, rays, g.min_range, g.max_range))
    return np.concatenate(parts) if parts else None


def _load_mesh(path: Path):
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "ground-truth mesh not found")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:
        raise DatasetError(path, f"cannot read mesh: {exc}") from None
    return mesh


def similarity_icp(
    points: np.ndarray,
    tree: cKDTree,
    samples: np.ndarray,
    init: np.ndarray,
    iters: int = 30,
    trim: float = 0.8,
    mode: IcpMode = "symmetric",
    seed: int = 0,
) -> np.ndarray:
    """Refine a 4x4 similarity ``init`` so that ``init @ points`` (N, 3) lies on the GT
    ``samples`` (M, 3) (``tree`` is their k-d tree). Returns the refined 4x4 (sR | t).

    Each step pairs every point with its nearest GT sample, keeps the ``trim`` closest pairs
    (distance at most ``d_trim``) and re-solves Umeyama on them, by ``mode``:

    * ``"one-sided"``: those pairs alone, scale free. The objective only counts the points'
      distance to the GT, so a map with misplaced parts can lower it by shrinking onto the GT
      surface (the rule of earlier releases);
    * ``"symmetric"`` (default): also every GT sample within ``d_trim`` of the map (the part
      of the truth the map covers) paired with its nearest point, as many pairs as the first
      side: a trimmed Chamfer distance, which a shrinking map raises again as it uncovers
      truth;
    * ``"rigid"``: the one-sided pairs with ``init``'s scale kept.
    """
    if mode not in ("symmetric", "one-sided", "rigid"):
        raise ValueError(f"unknown ICP mode {mode!r}")
    rng = np.random.default_rng(seed)
    S = init.copy()
    s0 = float(np.cbrt(np.linalg.det(S[:3, :3])))
    for _ in range(iters):
        p = points @ S[:3, :3].T + S[:3, 3]
        d, j = tree.query(p, k=1, workers=-1)
        d_trim = np.quantile(d, trim)
        keep = d <= d_trim
        if keep.sum() < 10:
            break
        src, dst = points[keep], samples[j[keep]]
        if mode == "symmetric":
            d_gt, i_gt = cKDTree(p).query(samples, k=1, workers=-1)
            covered = np.flatnonzero(d_gt <= d_trim)
            if len(covered) > len(src):
                covered = rng.choice(covered, len(src), replace=False)
            src = np.concatenate([src, points[i_gt[covered]]])
            dst = np.concatenate([dst, samples[covered]])
        if mode == "rigid":
            _, R, t = umeyama(s0 * src, dst, with_scale=False)
            s = s0
        else:
            s, R, t = umeyama(src, dst, with_scale=True)
        S_new = np.eye(4)
        S_new[:3, :3], S_new[:3, 3] = s * R, t
        if np.abs(S_new - S).max() < 1e-5:
            S = S_new
            break
        S = S_new
    return S


@dataclass
class EvalResult:
    """Everything ``metrics.json`` holds for one run."""

    method: str
    produced: bool
    scene: SurfaceMetrics | None = None
    objects_surface: SurfaceMetrics | None = None
    sizes: SizeTable | None = None
    occupancy_gt: OccupancyMetrics | None = None
    occupancy_surface: OccupancyMetrics | None = None
    trajectory: TrajectoryMetrics | None = None
    alignment: dict[str, Any] = field(default_factory=lambda: {"kind": "none", "scale": 1.0})
    points_outside_roi: int = 0
    """Points left out of the surface metrics: outside the ROI, where there are no GT samples."""
    run: dict[str, Any] = field(default_factory=dict)
    dataset: dict[str, Any] = field(default_factory=dict)
    points_eval: np.ndarray | None = None
    """The (aligned) points that were scored, kept for figures; not serialised."""
    colors_eval: np.ndarray | None = None

    @property
    def mean_size_error_pct(self) -> float:
        return 100.0 * self.sizes.mean_abs_rel_error if self.sizes else float("nan")

    @property
    def scale_bias_pct(self) -> float:
        return 100.0 * self.sizes.scale_bias if self.sizes else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "method": self.method,
            "dataset": self.dataset,
            "run": self.run,
            "reconstruction_produced": self.produced,
            "alignment": self.alignment,
            "surface": {
                "scene": self.scene.to_dict() if self.scene else None,
                "objects": self.objects_surface.to_dict() if self.objects_surface else None,
                "points_outside_roi": self.points_outside_roi,
            },
            "object_sizes": self.sizes.to_dict() if self.sizes else None,
            "occupancy": {
                "vs_gt_occupancy": self.occupancy_gt.to_dict() if self.occupancy_gt else None,
                "vs_gt_surface": self.occupancy_surface.to_dict()
                if self.occupancy_surface
                else None,
            },
            "trajectory": self.trajectory.to_dict() if self.trajectory else None,
        }

    def write(self, path: str | Path) -> None:
        """Write ``metrics.json`` atomically (NaN becomes ``null``)."""
        write_json(path, _nan_to_none(self.to_dict()))


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, float | np.floating) and not np.isfinite(obj):
        return None
    return obj


def dataset_info(dataset: Dataset) -> dict[str, Any]:
    """The few dataset facts a report needs (name, root, NTU, preset when known)."""
    md = dataset.metadata or {}
    info = {"name": dataset.name, "root": str(dataset.root)}
    for key in ("ntu", "preset", "seed", "source"):
        if key in md:
            info[key] = md[key]
    if "ntu" not in info and isinstance(md.get("water"), dict) and "ntu" in md["water"]:
        info["ntu"] = md["water"]["ntu"]
    return info


def reference_camera_poses(dataset: Dataset) -> tuple[np.ndarray, np.ndarray] | None:
    """Reference camera trajectory (timestamps (N,), T_WC (N, 4, 4)) for trajectory errors.

    The true poses when the ground truth carries them (simulated data:
    ``GroundTruth.camera_poses``, one per optical frame), else the recorded arm poses.
    """
    if dataset.optical is None or not dataset.optical.frames:
        return None
    t = dataset.optical.timestamps()
    gt = dataset.ground_truth
    if gt is not None and gt.camera_poses is not None and len(gt.camera_poses) == len(t):
        return t, np.asarray(gt.camera_poses, dtype=np.float64)
    return t, dataset.optical.poses()


def evaluate_points(
    points: np.ndarray | None,
    prepared: PreparedGroundTruth,
    *,
    method: str = "sonar-mast3r",
    colors: np.ndarray | None = None,
    alignment: Literal["none", "sim3"] = "none",
    est_poses: tuple[np.ndarray, np.ndarray] | None = None,
    ref_poses: tuple[np.ndarray, np.ndarray] | None = None,
    grid=None,
) -> EvalResult:
    """Score reconstructed points (N, 3) (and optionally a voxel grid and keyframe poses).

    Args:
        points: world-frame points or None (no reconstruction).
        prepared: GT samples (:class:`PreparedGroundTruth`).
        alignment: ``"sim3"`` aligns points and poses to GT first (methods without metric
            scale or world frame); ``"none"`` scores them as they are.
        est_poses: (timestamps, T_WC) of the estimated keyframes.
        ref_poses: (timestamps, T_WC) reference camera trajectory.
        grid: an :class:`OccupancyGrid` to score by IoU.
    """
    cfg = prepared.config
    rng = np.random.default_rng(cfg.seed)
    res = EvalResult(method=method, produced=points is not None and len(points) > 0)
    traj_T_ref = traj_T_est = None
    if est_poses is not None and ref_poses is not None and len(est_poses[0]):
        T_ref_i, valid = interpolate_poses(ref_poses[0], ref_poses[1], est_poses[0])
        if valid.any():
            traj_T_ref, traj_T_est = T_ref_i[valid], est_poses[1][valid]

    S = np.eye(4)
    if res.produced:
        pts = np.asarray(points, dtype=np.float64)
        finite = np.all(np.isfinite(pts), axis=1)
        pts = pts[finite]
        cols = None if colors is None else np.asarray(colors)[finite]
        if len(pts) > cfg.max_points:
            keep = np.sort(rng.choice(len(pts), cfg.max_points, replace=False))
            pts = pts[keep]
            cols = None if cols is None else cols[keep]
        if alignment == "sim3":
            from_trajectory = traj_T_est is not None and len(traj_T_est) >= 3
            if from_trajectory:
                s, R, t = umeyama(traj_T_est[:, :3, 3], traj_T_ref[:, :3, 3], with_scale=True)
                S[:3, :3], S[:3, 3] = s * R, t
            else:  # no usable trajectory: start from matching centroids and spreads
                s = np.sqrt(prepared.object_samples.var(0).sum() / max(pts.var(0).sum(), 1e-12))
                S[:3, :3] = s * np.eye(3)
                S[:3, 3] = prepared.object_samples.mean(0) - s * pts.mean(0)
            sub = pts
            if len(pts) > cfg.icp_points:
                sub = pts[rng.choice(len(pts), cfg.icp_points, replace=False)]
            mode = cfg.icp
            if mode == "rigid" and not from_trajectory:
                mode = "symmetric"  # no trajectory to take the scale from
            gt = prepared.samples
            if mode == "symmetric" and len(gt) > cfg.icp_gt_points:
                gt = gt[rng.choice(len(gt), cfg.icp_gt_points, replace=False)]
            tree = prepared.tree if gt is prepared.samples else cKDTree(gt)
            S = similarity_icp(sub, tree, gt, S, cfg.icp_iters, cfg.icp_trim, mode, cfg.seed)
            pts = pts @ S[:3, :3].T + S[:3, 3]
            scale = float(np.cbrt(np.linalg.det(S[:3, :3])))
            res.alignment = {
                "kind": "sim3",
                "scale": scale,
                "icp": mode,
                "matrix": S.tolist(),
            }
        res.points_eval, res.colors_eval = pts, cols
        # the GT surface is sampled inside the ROI only: score the points there too
        roi = pts
        if cfg.roi_lo is not None and cfg.roi_hi is not None:
            roi = pts[np.all((pts >= cfg.roi_lo) & (pts <= cfg.roi_hi), axis=1)]
        res.points_outside_roi = len(pts) - len(roi)
        res.scene = surface_metrics(
            roi, prepared.samples, cfg.thresholds, gt_tree=prepared.tree, observed=prepared.observed
        )
        res.objects_surface = surface_metrics(
            prepared.object_region(roi),
            prepared.object_samples,
            cfg.thresholds,
            observed=prepared.object_observed,
        )
        res.sizes = size_table(pts, prepared.gt.objects, cfg.objects, prepared.gt.floor)
    elif prepared.gt.objects:
        res.sizes = size_table(np.zeros((0, 3)), prepared.gt.objects, cfg.objects)
    if traj_T_est is not None:
        if alignment == "sim3" and not res.produced:  # no map to align: the trajectory itself
            res.trajectory, _ = trajectory_errors(traj_T_est, traj_T_ref, alignment="sim3")
        elif alignment == "sim3":
            T_al = np.einsum("ij,njk->nik", S, traj_T_est)
            s = np.cbrt(np.linalg.det(S[:3, :3]))
            T_al[:, :3, :3] /= s  # keep rotations orthonormal; positions carry the scale
            res.trajectory, _ = trajectory_errors(T_al, traj_T_ref, alignment="none")
            res.trajectory.alignment = "sim3"
            res.trajectory.scale = float(s)
        else:
            res.trajectory, _ = trajectory_errors(traj_T_est, traj_T_ref, alignment="none")
    if grid is not None:
        # both counted inside the workspace ROI (the GT samples only cover the ROI)
        lo, hi = cfg.roi_lo, cfg.roi_hi
        res.occupancy_surface = surface_iou(grid, prepared.samples, lo, hi)
        if prepared.gt.occupancy is not None:
            res.occupancy_gt = grid_iou(grid, prepared.gt.occupancy, lo, hi)
    return res


def evaluate_run(
    run: RunOutputs,
    dataset: Dataset,
    *,
    prepared: PreparedGroundTruth | None = None,
    method: str | None = None,
    alignment: Literal["none", "sim3"] | None = None,
    config: EvalConfig | None = None,
) -> EvalResult:
    """Evaluate a loaded run directory against ``dataset``'s ground truth.

    ``method`` and ``alignment`` default to what ``run.json`` says (``"method"``,
    ``"metric": false`` -> sim3 alignment), else ``"sonar-mast3r"`` (``"acoustic grid"`` for
    a folder with only ``occupancy.npz``) / ``"none"``.
    """
    prepared = prepared or PreparedGroundTruth.from_dataset(dataset, config)
    info = run.run_info or {}
    grid_only = run.points is None and run.grid is not None and not info
    method = method or str(info.get("method", "acoustic grid" if grid_only else "sonar-mast3r"))
    if alignment is None:
        alignment = "sim3" if info.get("metric") is False else "none"
    est = None
    if run.keyframe_poses is not None and len(run.keyframe_poses):
        est = (run.keyframe_times, run.keyframe_poses)
    res = evaluate_points(
        run.points,
        prepared,
        method=method,
        colors=run.colors,
        alignment=alignment,
        est_poses=est,
        ref_poses=reference_camera_poses(dataset),
        grid=run.grid,
    )
    res.dataset = dataset_info(dataset)
    res.run = {
        "dir": str(run.root),
        "frame_modes": run.frame_modes,
        "fallback": info.get("fallback"),
    }
    for key in ("backend", "frames_per_second", "fps", "n_keyframes", "totals"):
        if key in info:
            res.run[key] = info[key]
    return res
