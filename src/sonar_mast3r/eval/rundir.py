"""Reading what a run wrote, for evaluation.

A fusion run directory (``sonar-mast3r run --out DIR``) holds ``reconstruction.ply``,
``keyframes.npz``, ``trajectory.tum``, ``frames.jsonl`` and ``run.json``; an acoustic run
(``sonar-mast3r acoustic``) holds ``occupancy.npz``. Either or both may be present; what is
absent is reported as absent, never invented.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.eval.trajectory import read_tum
from sonar_mast3r.io.grid import OccupancyGrid


@dataclass(eq=False)
class RunOutputs:
    """The evaluable products of one run."""

    root: Path
    points: np.ndarray | None = None
    """Reconstructed points, world frame, float64 (N, 3); None when no PLY was written."""
    colors: np.ndarray | None = None
    """uint8 RGB (N, 3) or None."""
    keyframe_times: np.ndarray | None = None
    keyframe_poses: np.ndarray | None = None
    """Keyframe camera-to-world poses (K, 4, 4) from ``trajectory.tum``."""
    grid: OccupancyGrid | None = None
    run_info: dict[str, Any] = field(default_factory=dict)
    frame_modes: dict[str, int] = field(default_factory=dict)
    """Count of frames per mode (init / track / keyframe / recovery / dropped)."""


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices (N, 3) float64 and colours (N, 3) uint8 (or None) of a PLY point cloud/mesh."""
    import trimesh

    path = Path(path)
    try:
        obj = trimesh.load(path, process=False)
    except Exception as exc:
        raise DatasetError(path, f"cannot read PLY: {exc}") from None
    verts = np.asarray(getattr(obj, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    colors = None
    c = getattr(obj, "colors", None)
    if c is None and hasattr(obj, "visual"):
        c = getattr(obj.visual, "vertex_colors", None)
    if c is not None and len(c) == len(verts) and len(verts):
        colors = np.asarray(c)[:, :3].astype(np.uint8)
    return verts, colors


def write_ply_points(
    path: str | Path, points: np.ndarray, colors: np.ndarray | None = None
) -> None:
    """Write a binary PLY point cloud atomically (float32 xyz, optional uint8 rgb)."""
    from sonar_mast3r.io.atomic import write_bytes

    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    props = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.zeros(len(pts), dtype=props)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        arr["red"], arr["green"], arr["blue"] = c[:, 0], c[:, 1], c[:, 2]
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(pts)}\n"
    names = {"<f4": "float", "u1": "uchar"}
    header += "".join(f"property {names[t]} {n}\n" for n, t in props) + "end_header\n"
    write_bytes(path, header.encode("ascii") + arr.tobytes())


def load_run(run_dir: str | Path) -> RunOutputs:
    """Read a run directory; raises :class:`DatasetError` when it holds nothing evaluable."""
    root = Path(run_dir)
    if not root.is_dir():
        raise DatasetError(root, "run directory not found")
    out = RunOutputs(root)
    ply = root / "reconstruction.ply"
    if ply.is_file():
        out.points, out.colors = read_ply_points(ply)
    tum = root / "trajectory.tum"
    if tum.is_file():
        out.keyframe_times, out.keyframe_poses = read_tum(tum)
    occ = root / "occupancy.npz"
    if occ.is_file():
        out.grid = OccupancyGrid.load(occ)
    rj = root / "run.json"
    if rj.is_file():
        try:
            info = json.loads(rj.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(rj, f"not valid JSON: {exc}") from None
        if not isinstance(info, dict):
            raise DatasetError(rj, f"expected a JSON object, got {type(info).__name__}")
        out.run_info = info
    fj = root / "frames.jsonl"
    if fj.is_file():
        modes: Counter[str] = Counter()
        try:
            text = fj.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise DatasetError(fj, f"not a UTF-8 JSON-lines file: {exc}") from None
        for lineno, line in enumerate(text.splitlines(), 1):
            if not line.strip():
                continue
            try:
                modes[str(json.loads(line).get("mode", "unknown"))] += 1
            except (json.JSONDecodeError, AttributeError):
                raise DatasetError(fj, f"line {lineno} is not a JSON object") from None
        out.frame_modes = dict(modes)
    if out.points is None and out.grid is None:
        raise DatasetError(
            root,
            "no reconstruction.ply or occupancy.npz here: is this the --out folder of "
            "`sonar-mast3r run` or `sonar-mast3r acoustic`?",
        )
    return out
