"""Live view and headless recording of a fusion run with rerun-sdk.

``--viz rerun`` spawns (or connects to) the rerun viewer; ``--viz rrd:FILE`` records a ``.rrd``
file without a display (open it later with ``rerun FILE``). Logged per frame, on the ``frame``
timeline: the rectified camera image, the acoustic depth ``D_A``, the Ω_M' matches drawn between
the reference and the current image, the camera frustum at the arm pose. After each new keyframe:
every keyframe's metric pointmap in the world frame, keyframe frusta at their final poses. Once:
the acoustic voxel grid (occupied voxel centres). World frame: the dataset's (metres).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sonar_mast3r.errors import ConfigError

MAX_MATCH_LINES = 300
MAX_MAP_POINTS = 400_000


def check_viz_spec(spec: str) -> Path | None:
    """The ``.rrd`` path of ``"rrd:FILE"``, None for ``"rerun"``; a ConfigError for anything
    else (an empty name, a folder), before any work is done."""
    if spec == "rerun":
        return None
    name = spec[4:].strip() if spec.startswith("rrd:") else ""
    if not name:
        raise ConfigError(f"--viz must be 'rerun' or 'rrd:FILE', got {spec!r}")
    path = Path(name)
    if path.is_dir():
        raise ConfigError(f"--viz {spec}: {path} is a folder; name the .rrd file to write")
    return path


class RerunObserver:
    """A :class:`~sonar_mast3r.fusion.pipeline.PipelineObserver` logging to one rerun recording."""

    def __init__(self, recording: Any, grid: Any = None) -> None:
        self.rec = recording
        self._grid_logged = False
        self.grid = grid

    @classmethod
    def from_spec(cls, spec: str, grid: Any = None) -> RerunObserver:
        """``"rerun"`` (live viewer) or ``"rrd:FILE"`` (headless recording)."""
        path = check_viz_spec(spec)
        try:
            import rerun as rr
        except ImportError:
            raise ConfigError("--viz needs rerun-sdk: pip install rerun-sdk") from None
        rec = rr.RecordingStream("sonar-mast3r")
        try:
            if path is None:
                rec.spawn()
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                rec.save(str(path))
        except (OSError, RuntimeError) as exc:
            where = "the viewer" if path is None else str(path)
            raise ConfigError(f"--viz {spec}: cannot open {where}: {exc}") from None
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        return cls(rec, grid)

    def _log_grid(self) -> None:
        import rerun as rr

        if self.grid is None or self._grid_logged:
            return
        c = self.grid.occupied_centers()
        h = 0.5 * float(self.grid.voxel_size)
        self.rec.log(
            "world/acoustic_grid",
            rr.Boxes3D(centers=c, half_sizes=np.full_like(c, h), colors=[90, 140, 220, 120]),
            static=True,
        )
        self._grid_logged = True

    def _log_camera(self, path: str, T: np.ndarray, K: np.ndarray, W: int, H: int) -> None:
        import rerun as rr

        s = float(np.cbrt(abs(np.linalg.det(T[:3, :3]))))
        self.rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3] / s))
        # rerun's pixel space has pixel centres at +0.5 (its default principal point is W / 2);
        # ours (OpenCV) at integers: shift the principal point so the frustum matches the image
        K = np.array(K, dtype=np.float64, copy=True)
        K[:2, 2] += 0.5
        self.rec.log(
            path,
            rr.Pinhole(
                image_from_camera=K,
                width=W,
                height=H,
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.05,
            ),
        )

    def on_frame(self, pipeline: Any, frame: Any, info: Any) -> None:
        import rerun as rr

        self._log_grid()
        rec = self.rec
        rec.set_time("frame", sequence=int(frame.index))
        K, W, H = pipeline.camera.K, pipeline.W, pipeline.H
        self._log_camera("world/camera", np.asarray(frame.pose), K, W, H)
        rec.log("world/camera/image", rr.Image(info.image))
        if info.D_A is not None:
            d = info.D_A.detach().cpu().numpy()
            rec.log("acoustic_depth", rr.DepthImage(np.nan_to_num(d, nan=0.0), meter=1.0))
        if info.reference_image is not None and info.matches_ref is not None:
            both = np.concatenate((info.reference_image, info.image), axis=1)
            rec.log("matches/image", rr.Image(both))
            mr = info.matches_ref.detach().cpu().numpy()
            mf = info.matches_frame.detach().cpu().numpy()
            if len(mr) > MAX_MATCH_LINES:
                sel = np.linspace(0, len(mr) - 1, MAX_MATCH_LINES).astype(int)
                mr, mf = mr[sel], mf[sel]
            # pixel index -> rerun 2-D coordinates of that pixel's centre (+0.5)
            a = np.stack((mr % W, mr // W), -1).astype(np.float32) + 0.5
            b = np.stack((mf % W + W, mf // W), -1).astype(np.float32) + 0.5
            rec.log("matches/lines", rr.LineStrips2D(np.stack((a, b), 1), colors=[40, 220, 90]))
        r = pipeline.results[-1] if pipeline.results else None
        if r is not None:
            rec.log("mode", rr.TextLog(f"{r.mode} a_match={r.alpha_match} s_m={r.s_m} s_p={r.s_p}"))
            if r.alpha_match is not None:
                rec.log("alpha_match", rr.Scalars(float(r.alpha_match)))

    def on_map(self, pipeline: Any) -> None:
        import rerun as rr

        from sonar_mast3r.fusion import sim3

        pts, cols, _ = pipeline.point_cloud()
        if len(pts) > MAX_MAP_POINTS:
            sel = np.linspace(0, len(pts) - 1, MAX_MAP_POINTS).astype(int)
            pts, cols = pts[sel], cols[sel]
        self.rec.log("world/map", rr.Points3D(pts, colors=cols, radii=0.002))
        K, W, H = pipeline.camera.K, pipeline.W, pipeline.H
        for kf in pipeline.map.keyframes:
            T = sim3.matrix(pipeline.world_pose(kf.keyframe_id)).cpu().numpy()
            self._log_camera(f"world/keyframes/{kf.keyframe_id}", T, K, W, H)

    def close(self) -> None:
        self.rec.flush()
