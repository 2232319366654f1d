"""Run-directory outputs of the fusion pipeline, all written atomically.

* ``reconstruction.ply``: binary little-endian PLY, float32 x y z (world, metres) + uchar
  red green blue (histogram-corrected colours) of every fused keyframe pixel with
  ``C̄ > export_conf``.
* ``keyframes.npz``: per keyframe (K): ``frame_index``, ``timestamp``, ``T_arm`` (K, 4, 4) measured
  camera-to-world, ``T_opt`` (K, 8) optimised Sim(3) before X, ``T_world`` (K, 4, 4) final Sim(3)
  matrix ``X_c T̃_k`` (scale folded in), ``scale`` (K,) ``s_m s_p``, ``s_m``, ``s_p``,
  ``world_scale`` (K,), ``component`` (K,) root keyframe id, ``X`` (K, H, W, 3) canonical metric
  pointmaps (camera frame), ``C`` (K, H, W) mean confidences, ``N`` (K,), ``colors`` (K, H, W, 3)
  uint8 corrected, ``K`` (3, 3) network intrinsics, ``edges`` (E, 2) directed factors (a, b).
* ``trajectory.tum``: ``timestamp tx ty tz qx qy qz qw`` of the final keyframe poses.
* ``frames.jsonl``: one :class:`~sonar_mast3r.fusion.pipeline.FrameResult` per line.
* ``run.json``: configuration, versions, totals, frames/s.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from sonar_mast3r import __version__
from sonar_mast3r.fusion import sim3
from sonar_mast3r.fusion.pipeline import Pipeline
from sonar_mast3r.io.atomic import staged_outputs, write_bytes, write_json, write_npz, write_text
from sonar_mast3r.optical.color import correct_colors


@dataclass
class AcousticPoints:
    """Points of the acoustic model written into ``reconstruction.ply`` by the runner.

    ``mode == "replace"``: the optics failed and they are the whole map (paper: > 12 NTU);
    ``mode == "fill"``: they are added where the camera saw nothing.
    """

    points: np.ndarray
    """(N, 3) float32, world frame, metres."""
    colors: np.ndarray
    """(N, 3) uint8, projected from the camera frames."""
    mode: Literal["replace", "fill"]
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {
            "source": "acoustic",
            "mode": self.mode,
            "points": len(self.points),
            "reason": self.reason,
        }


OUTPUT_FILES = ("reconstruction.ply", "keyframes.npz", "trajectory.tum", "frames.jsonl", "run.json")


def ply_bytes(points: np.ndarray, colors: np.ndarray) -> bytes:
    """Binary PLY of (N, 3) float points with (N, 3) uint8 colours."""
    n = len(points)
    rec = np.empty(
        n,
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ],
    )
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment sonar-mast3r fused keyframes (metres, world)\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    return header.encode("ascii") + rec.tobytes()


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back a PLY written by :func:`ply_bytes`: (N, 3) float32 points, (N, 3) uint8 colours."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(
        next(
            ln for ln in data[:end].decode().splitlines() if ln.startswith("element vertex")
        ).split()[-1]
    )
    rec = np.frombuffer(
        data[end:],
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ],
        count=n,
    )
    pts = np.stack((rec["x"], rec["y"], rec["z"]), -1)
    cols = np.stack((rec["red"], rec["green"], rec["blue"]), -1)
    return pts, cols


def keyframe_arrays(pipe: Pipeline) -> dict[str, np.ndarray]:
    kfs = pipe.map.keyframes
    H, W = pipe.H, pipe.W
    if not kfs:
        z = np.zeros
        return {
            "frame_index": z(0, np.int64),
            "timestamp": z(0),
            "T_arm": z((0, 4, 4)),
            "T_opt": z((0, 8)),
            "T_world": z((0, 4, 4)),
            "scale": z(0),
            "s_m": z(0),
            "s_p": z(0),
            "world_scale": z(0),
            "component": z(0, np.int64),
            "X": z((0, H, W, 3), np.float32),
            "C": z((0, H, W), np.float32),
            "N": z(0, np.int64),
            "colors": z((0, H, W, 3), np.uint8),
            "K": pipe.camera.K,
            "edges": z((0, 2), np.int64),
        }
    Tw = torch.stack([pipe.world_pose(k.keyframe_id) for k in kfs])  # type: ignore[arg-type]
    cc = pipe.config.keyframes.color_correction
    return {
        "frame_index": np.array([k.frame_index for k in kfs], dtype=np.int64),
        "timestamp": np.array([k.timestamp for k in kfs]),
        "T_arm": np.stack([k.T_WC for k in kfs]),
        "T_opt": torch.stack([pipe.map.poses[k.keyframe_id] for k in kfs]).cpu().numpy(),  # type: ignore[index]
        "T_world": sim3.matrix(Tw).cpu().numpy(),
        "scale": np.array([k.s_m * k.s_p for k in kfs]),
        "s_m": np.array([k.s_m for k in kfs]),
        "s_p": np.array([k.s_p for k in kfs]),
        "world_scale": sim3.scale(Tw).cpu().numpy(),
        "component": np.array([pipe.map.component_of[k.keyframe_id] for k in kfs], dtype=np.int64),  # type: ignore[index]
        "X": torch.stack([k.X for k in kfs]).reshape(-1, H, W, 3).float().cpu().numpy(),
        "C": torch.stack([k.C_mean for k in kfs]).reshape(-1, H, W).float().cpu().numpy(),
        "N": np.array([k.N for k in kfs], dtype=np.int64),
        "colors": np.stack([correct_colors(k.image, cc) for k in kfs]),
        "K": pipe.camera.K,
        "edges": np.array(pipe.graph.edges(), dtype=np.int64).reshape(-1, 2),
    }


def tum_text(timestamps: np.ndarray, T: np.ndarray) -> str:
    """TUM trajectory lines from (N,) times and (N, 4, 4) similarity/rigid poses."""
    x = sim3.from_matrix(torch.as_tensor(T, dtype=torch.float64)).numpy()
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera, metres)"]
    for t, v in zip(timestamps, x, strict=True):
        lines.append(f"{t:.6f} " + " ".join(f"{c:.9f}" for c in v[:7]))
    return "\n".join(lines) + "\n"


def write_outputs(
    out: str | Path,
    pipe: Pipeline,
    *,
    extra: dict[str, Any] | None = None,
    wall_s: float | None = None,
    cloud: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    fallback: AcousticPoints | None = None,
) -> dict[str, Path]:
    """Write the five run files into ``out``; returns their paths.

    ``cloud``: ``pipe.point_cloud()`` when the caller already has it (it is not recomputed).

    ``fallback``: acoustic points that replace the optical map in ``reconstruction.ply`` (the
    optics failed) or are added to it (where the camera saw nothing); ``run.json`` says so
    under ``fallback``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts, cols, _ = cloud if cloud is not None else pipe.point_cloud()
    n_optical = len(pts)
    if fallback is not None and fallback.mode == "replace":
        pts, cols = fallback.points, fallback.colors
    elif fallback is not None:
        pts = np.concatenate([np.asarray(pts, np.float32), fallback.points.astype(np.float32)])
        cols = np.concatenate([np.asarray(cols, np.uint8), fallback.colors.astype(np.uint8)])
    arr = keyframe_arrays(pipe)
    run = _run_record(pipe, len(pts), n_optical, extra, wall_s, fallback)
    with staged_outputs(out) as stage:  # the five files replace an earlier run's together
        write_bytes(stage("reconstruction.ply"), ply_bytes(pts, cols))
        write_npz(stage("keyframes.npz"), **arr)
        write_text(stage("trajectory.tum"), tum_text(arr["timestamp"], arr["T_world"]))
        lines = "".join(json.dumps(r.to_json()) + "\n" for r in pipe.results)
        write_text(stage("frames.jsonl"), lines)
        write_json(stage("run.json"), run)
    return {name: out / name for name in OUTPUT_FILES}


def _run_record(
    pipe: Pipeline,
    n_points: int,
    n_optical: int,
    extra: dict[str, Any] | None,
    wall_s: float | None,
    fallback: AcousticPoints | None,
) -> dict[str, Any]:
    """The content of ``run.json``: versions, configuration, totals and timings."""
    processed = [r for r in pipe.results if r.mode != "dropped"]
    ms_total = sum(r.ms.get("total", 0.0) for r in processed)
    stage_ms: dict[str, float] = {}
    for r in processed:
        for k, v in r.ms.items():
            stage_ms[k] = stage_ms.get(k, 0.0) + v
    summary = pipe.summary()
    return {
        "tool": "sonar-mast3r run",
        "version": __version__,
        "versions": {
            "sonar_mast3r": __version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "backend": pipe.model.name,
        "device": str(pipe.device),
        "camera": {"width": pipe.W, "height": pipe.H, "K": pipe.camera.K},
        "config": pipe.config.model_dump(mode="json"),
        "totals": {
            **summary,
            "points": n_points,
            "optical_points": n_optical,
            "mean_ms_per_stage": {k: v / max(len(processed), 1) for k, v in stage_ms.items()},
        },
        "frames_per_second": (len(processed) / (ms_total / 1e3)) if ms_total > 0 else None,
        "wall_seconds": wall_s,
        "fallback": None if fallback is None else fallback.to_json(),
        **(extra or {}),
    }
