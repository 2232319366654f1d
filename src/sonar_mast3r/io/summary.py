"""Plain-data summaries and soft consistency checks of a loaded :class:`Dataset`.

Used by ``sonar-mast3r info`` / ``validate``; the hard checks (shapes, poses, timestamps)
already happen in the readers, which raise. The checks here find things that are legal but
suspicious (empty passes, black images, long time gaps) and return them as messages.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from sonar_mast3r.io.camera import FisheyeCamera
from sonar_mast3r.io.dataset import AcousticPass, Dataset, OpticalPass


def summarize(ds: Dataset, layout: str | None = None) -> dict[str, Any]:
    """A JSON-serialisable summary: passes (counts, geometry/camera, time span, positions),
    calibration, ground truth and metadata."""
    out: dict[str, Any] = {"name": ds.name, "root": str(ds.root), "layout": layout}
    if ds.acoustic is not None:
        g = ds.acoustic.geometry
        frames = ds.acoustic.frames
        out["acoustic"] = {
            "frames": len(frames),
            "geometry": {
                "model": g.model,
                "layout": g.layout,
                "image_shape": list(g.image_shape()),
                "cartesian_mirrored": g.cartesian_mirrored,
                "n_beams": g.n_beams,
                "n_ranges": g.n_ranges,
                "range_m": [g.min_range, g.max_range],
                "range_resolution_m": g.range_resolution,
                "azimuth_fov_deg": math.degrees(g.azimuth_fov),
                "elevation_aperture_deg": math.degrees(g.elevation_aperture),
                "frequency_hz": g.frequency_hz,
                "explicit_tables": g.beam_angles_table is not None or g.ranges_table is not None,
            },
            "image_dtype": str(frames[0].image.dtype) if frames else None,
            "mean_intensity": (
                float(np.mean([f.image.mean() for f in frames])) if frames else None
            ),
            **_trajectory(ds.acoustic),
        }
    if ds.optical is not None:
        c = ds.optical.camera
        cam: dict[str, Any] = {
            "model": c.model,
            "size": [c.width, c.height],
            "fx": c.fx,
            "fy": c.fy,
            "cx": c.cx,
            "cy": c.cy,
        }
        if isinstance(c, FisheyeCamera):
            cam["k"] = list(c.k)
        out["optical"] = {
            "frames": len(ds.optical.frames),
            "camera": cam,
            "depth_frames": sum(f.depth is not None for f in ds.optical.frames),
            **_trajectory(ds.optical),
        }
    out["calibration"] = {
        "T_wrist_sonar": ds.calibration.T_wrist_sonar is not None,
        "T_wrist_camera": ds.calibration.T_wrist_camera is not None,
    }
    gt = ds.ground_truth
    if gt is not None:
        occ = gt.occupancy
        out["ground_truth"] = {
            "scene_mesh": str(gt.scene_mesh_path) if gt.scene_mesh_path else None,
            "objects": [
                {"name": o.name, "size_m": float(o.size), "size_definition": o.size_definition}
                for o in gt.objects
            ],
            "occupancy": None
            if occ is None
            else {
                "shape": list(occ.shape),
                "voxel_size_m": float(occ.voxel_size),
                "occupied_voxels": int(np.count_nonzero(occ.occupied)),
            },
            "true_sonar_poses": getattr(gt, "sonar_poses", None) is not None,
            "true_camera_poses": getattr(gt, "camera_poses", None) is not None,
        }
    out["metadata"] = ds.metadata
    return out


def _trajectory(p: AcousticPass | OpticalPass) -> dict[str, Any]:
    if not p.frames:
        return {"time_s": None, "position_min_m": None, "position_max_m": None, "path_m": 0.0}
    t = p.timestamps()
    pos = p.poses()[:, :3, 3]
    return {
        "time_s": [float(t[0]), float(t[-1])],
        "rate_hz": float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 else None,
        "position_min_m": pos.min(0).round(4).tolist(),
        "position_max_m": pos.max(0).round(4).tolist(),
        "path_m": float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()),
    }


def check_dataset(ds: Dataset, *, parse_meshes: bool = False) -> list[str]:
    """Soft checks of a loaded dataset; returns human-readable warnings (empty = all fine).

    ``parse_meshes`` also loads the ground-truth meshes with trimesh (slower).
    """
    warn: list[str] = []
    if ds.acoustic is None and ds.optical is None:
        warn.append("the dataset has neither an acoustic nor an optical pass")
    for name, p in (("acoustic", ds.acoustic), ("optical", ds.optical)):
        if p is None:
            continue
        if not p.frames:
            warn.append(f"{name} pass has no frames")
            continue
        blank = [f.index for f in p.frames if not np.any(f.image)]
        if blank:
            warn.append(f"{name}: {len(blank)} all-black frames (first index {blank[0]})")
        t = p.timestamps()
        if len(t) > 2:
            dt = np.diff(t)
            med = float(np.median(dt))
            gaps = np.nonzero(dt > 5 * med)[0]
            if gaps.size:
                i = int(gaps[0])
                warn.append(
                    f"{name}: {gaps.size} time gaps > 5x the median step {med:.3g} s "
                    f"(first after index {p.frames[i].index}: {dt[i]:.3g} s)"
                )
    if ds.optical is not None:
        bad = [
            f.index for f in ds.optical.frames if f.depth is not None and np.all(np.isnan(f.depth))
        ]
        if bad:
            warn.append(f"optical: {len(bad)} depth maps are all NaN (first index {bad[0]})")
    gt = ds.ground_truth
    if gt is not None and parse_meshes:
        meshes: list[tuple[str, Path]] = []
        if gt.scene_mesh_path is not None:
            meshes.append(("scene", Path(gt.scene_mesh_path)))
        meshes += [(o.name, Path(o.mesh_path)) for o in gt.objects if o.mesh_path is not None]
        for label, path in meshes:
            warn.extend(_check_mesh(label, path))
    return warn


def _check_mesh(label: str, path: Path) -> list[str]:
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # any parser failure is reported, not raised
        return [f"ground-truth mesh {label!r} ({path}) cannot be parsed: {exc}"]
    if len(mesh.faces) == 0:
        return [f"ground-truth mesh {label!r} ({path}) has no faces"]
    return []
