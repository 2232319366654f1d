"""Orchestration: scene -> trajectories -> sonar and camera passes -> ground truth -> Dataset.

:func:`simulate` makes one dataset; :func:`simulate_turbidity_sweep` makes several that share
geometry, trajectories, ray casts and sonar frames and differ only in the water's turbidity
(each camera frame is cast once and re-shaded per level, spec section 8.2).
"""

from __future__ import annotations

import functools
import math
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from sonar_mast3r.io.camera import CameraFrame
from sonar_mast3r.io.dataset import (
    AcousticPass,
    Calibration,
    Dataset,
    GroundTruth,
    OpticalPass,
)
from sonar_mast3r.io.sonar import SonarFrame
from sonar_mast3r.sim.config import PRESET_NTU, SimConfig
from sonar_mast3r.sim.scene import Scene, build_scene, stream
from sonar_mast3r.sim.trajectory import (
    Trajectory,
    object_centric_trajectory,
    pass_timing,
    perturb_extrinsic,
    pose_noise,
    rig_extrinsics,
    sensor_poses,
    sweep_trajectory,
)


def _progress(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
        transient=True,
    )


class Simulator:
    """Builds the scene and passes of one configuration (built lazily, reused across levels)."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config

    # ------------------------------------------------------------------ components

    @functools.cached_property
    def scene(self) -> Scene:
        return build_scene(self.config.scene, self.config.seed)

    @functools.cached_property
    def caster(self):
        from sonar_mast3r.sim.raycast import RayCaster

        return RayCaster(self.scene.meshes)

    @functools.cached_property
    def extrinsics(self) -> dict[str, np.ndarray]:
        """True and calibrated (perturbed) sensor-to-wrist extrinsics."""
        T_ws, T_wc = rig_extrinsics(self.config.rig)
        rng = stream(self.config.seed, "calibration")
        return {
            "sonar_true": T_ws,
            "camera_true": T_wc,
            "sonar_calib": perturb_extrinsic(T_ws, self.config.rig, rng),
            "camera_calib": perturb_extrinsic(T_wc, self.config.rig, rng),
        }

    @functools.cached_property
    def sweep(self) -> Trajectory:
        return sweep_trajectory(self.config.trajectory.sweep, self.extrinsics["sonar_true"])

    @functools.cached_property
    def tour(self) -> Trajectory:
        return object_centric_trajectory(
            self.config.trajectory.object_centric, self.scene, self.extrinsics["camera_true"]
        )

    @functools.cached_property
    def camera_renderer(self):
        from sonar_mast3r.sim.camera import CameraRenderer

        return CameraRenderer(self.scene, self.caster, self.config)

    @functools.cached_property
    def sonar_renderer(self):
        from sonar_mast3r.sim.sonar import SonarRenderer

        return SonarRenderer(self.scene, self.caster, self.config)

    def n_sonar(self) -> int:
        c = self.config
        if c.sonar_frames is not None:
            return c.sonar_frames
        return round(c.trajectory.sweep.duration_s * c.timing.rate_hz)

    def n_camera(self) -> int:
        c = self.config
        if c.camera_frames is not None:
            return c.camera_frames
        return math.floor(self.tour.duration * c.timing.rate_hz)

    # ------------------------------------------------------------------ poses

    @functools.cached_property
    def sonar_poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t_true, t_logged, true T_WS, measured T_WS) of the sweep."""
        c = self.config
        rng = stream(c.seed, "sonar_timing")
        tm = pass_timing(
            self.sweep,
            self.n_sonar(),
            0.0,
            c.timing.sonar_latency_s,
            c.timing.sonar_jitter_s,
            c.timing,
            rng,
        )
        noise = pose_noise(tm.t_logged, c.pose_noise, stream(c.seed, "pose_noise_sonar"))
        ex = self.extrinsics
        true, meas = sensor_poses(self.sweep, tm, ex["sonar_true"], ex["sonar_calib"], noise)
        return tm.t_true, tm.t_logged, true, meas

    @functools.cached_property
    def camera_poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t_true, t_logged, true T_WC, measured T_WC) of the object-centric pass, which
        starts one second after the sweep."""
        c = self.config
        t0 = self.n_sonar() / c.timing.rate_hz + 1.0
        rng = stream(c.seed, "camera_timing")
        tm = pass_timing(
            self.tour,
            self.n_camera(),
            t0,
            c.timing.cam_latency_s,
            c.timing.cam_jitter_s,
            c.timing,
            rng,
        )
        noise = pose_noise(tm.t_logged, c.pose_noise, stream(c.seed, "pose_noise_camera"))
        ex = self.extrinsics
        true, meas = sensor_poses(self.tour, tm, ex["camera_true"], ex["camera_calib"], noise)
        return tm.t_true, tm.t_logged, true, meas

    # ------------------------------------------------------------------ passes

    def _ordered(self, fn, n: int, bar, task):
        """``fn(i)`` for i in 0..n-1 on ``config.workers`` threads (Embree, NumPy and OpenCV
        release the GIL), yielded in order with a bounded look-ahead; results are identical to
        a serial run because every frame draws from its own random stream."""
        from concurrent.futures import ThreadPoolExecutor

        w = self.config.workers
        if w <= 1:
            for i in range(n):
                yield fn(i)
                bar.advance(task)
            return
        with ThreadPoolExecutor(w) as ex:
            pending = {}
            nxt = 0
            for i in range(n):
                while nxt < n and len(pending) < 2 * w:
                    pending[nxt] = ex.submit(fn, nxt)
                    nxt += 1
                yield pending.pop(i).result()
                bar.advance(task)

    def acoustic_pass(self, progress: bool = False) -> AcousticPass:
        """The sonar sweep (turbidity-independent)."""
        sr = self.sonar_renderer
        _, t_log, true, meas = self.sonar_poses
        seed = self.config.seed

        def ping(i: int) -> np.ndarray:
            return sr.render(true[i], stream(seed, "sonar_noise", i))

        frames = []
        with _progress(progress) as bar:
            task = bar.add_task("sonar pings", total=len(true))
            for i, img in enumerate(self._ordered(ping, len(true), bar, task)):
                frames.append(SonarFrame(img, float(t_log[i]), meas[i].copy(), index=i))
        return AcousticPass(sr.geometry, frames)

    def optical_passes(self, ntus: Sequence[float], progress: bool = False) -> list[OpticalPass]:
        """One camera pass per turbidity level; every frame is cast once and shaded per level
        (radiance in parallel, then the sensor with its auto-exposure state in frame order)."""
        from sonar_mast3r.sim.camera import AutoExposure

        cr = self.camera_renderer
        c = self.config
        _, t_log, true, meas = self.camera_poses
        frames: list[list[CameraFrame]] = [[] for _ in ntus]
        ae = [AutoExposure(c) for _ in ntus]
        gaps = c.camera.turbid_gaps
        n_sub = c.camera.motion_blur_subframes
        eff = [
            [next((g.ntu for g in gaps if g.start <= i < g.stop), n) for n in ntus]
            for i in range(len(true))
        ]
        for row in eff:
            for n in row:
                cr.medium(n)  # build the LUTs before the threads start

        def render(i: int):
            gbs = [cr.gbuffer(true[i])]
            if n_sub > 1:
                gbs += [cr.gbuffer(T) for T in self._blur_poses(i, n_sub)]
            depth = gbs[0].gt_depth() if c.ground_truth.camera_depth else None
            Ls = [sum(cr.radiance(gb, cr.medium(n)) for gb in gbs) / len(gbs) for n in eff[i]]
            return depth, Ls

        with _progress(progress) as bar:
            task = bar.add_task("camera frames", total=len(true))
            for i, (depth, Ls) in enumerate(self._ordered(render, len(true), bar, task)):
                for k, L in enumerate(Ls):
                    img, _ = cr.sensor(L, ae[k], stream(c.seed, "camera_noise", i))
                    frames[k].append(
                        CameraFrame(img, float(t_log[i]), meas[i].copy(), index=i, depth=depth)
                    )
        return [OpticalPass(cr.camera, f) for f in frames]

    def _blur_poses(self, i: int, n_sub: int) -> list[np.ndarray]:
        """Extra true poses across the exposure of camera frame ``i`` (motion blur)."""
        c = self.config
        t_true = self.camera_poses[0]
        span = max(len(t_true) - 1, 1) / c.timing.rate_hz
        scale = self.tour.duration / span
        tau0 = (t_true[i] - t_true[0]) * scale
        # the exposure, like a logging delay (pass_timing), is in nominal path time: a short
        # dataset that compresses the path must not stretch the blur with it
        taus = tau0 + np.linspace(0, c.camera.exposure_time_s, n_sub)[1:]
        return list(self.tour.at(taus) @ self.extrinsics["camera_true"])

    def ground_truth(self, mesh_dir: Path | None = None) -> GroundTruth:
        """Objects, occupancy and true poses; meshes written to ``mesh_dir`` when given."""
        from sonar_mast3r.sim.groundtruth import object_truths, occupancy_grid, write_meshes

        g = self.config.ground_truth
        scene_path = obj_dir = None
        if mesh_dir is not None:
            scene_path, obj_dir = write_meshes(self.scene, mesh_dir)
        occ = occupancy_grid(self.scene, g.voxel_size_m, g.roi_min, g.roi_max, kind="solid")
        return GroundTruth(
            scene_mesh_path=scene_path,
            objects=object_truths(self.scene, obj_dir),
            occupancy=occ,
            sonar_poses=self.sonar_poses[2].copy(),
            camera_poses=self.camera_poses[2].copy(),
            floor=self.scene.floor,
        )

    def metadata(self, ntu: float, preset: str | None) -> dict:
        from sonar_mast3r.sim.optics import water_iop

        c = self.config
        ex = self.extrinsics
        iop = water_iop(ntu, c.water, c.optics)
        return {
            "source": "sonar_mast3r.sim",
            "seed": c.seed,
            "ntu": float(ntu),
            "preset": preset,
            "iop": iop.to_dict(),
            "sim": {
                # the config that reproduces this dataset alone (its own turbidity)
                "config": c.with_updates(**{"water.ntu": float(ntu)}).model_dump(mode="json"),
                "T_wrist_sonar_true": ex["sonar_true"].tolist(),
                "T_wrist_camera_true": ex["camera_true"].tolist(),
                "sonar_t_true": self.sonar_poses[0].tolist(),
                "camera_t_true": self.camera_poses[0].tolist(),
                "object_order": [o.name for o in self.scene.objects],
            },
        }

    def datasets(
        self,
        levels: Mapping[str, float],
        out: Path | Mapping[str, Path] | None = None,
        *,
        overwrite: bool = False,
        progress: bool = False,
        contact_sheet: bool = True,
    ) -> dict[str, Dataset]:
        """Datasets for named turbidity levels (``{"A": 0.5, ...}``) sharing everything else.

        ``out``: a folder per level (mapping) or a parent folder (each level in
        ``out/<name>``); ``None`` keeps them in memory only.
        """
        names = list(levels)
        ntus = [float(levels[n]) for n in names]
        targets = {}
        if out is not None:
            from sonar_mast3r.io.native import check_target

            for n in names:  # before the rendering, not after it
                t = Path(out[n]) if isinstance(out, Mapping) else Path(out) / n
                targets[n] = check_target(t, overwrite)
        acoustic = self.acoustic_pass(progress) if self.n_sonar() > 0 else None
        optical = self.optical_passes(ntus, progress) if self.n_camera() > 0 else [None] * len(ntus)
        ex = self.extrinsics
        calib = Calibration(T_wrist_sonar=ex["sonar_calib"], T_wrist_camera=ex["camera_calib"])
        result: dict[str, Dataset] = {}
        with tempfile.TemporaryDirectory(prefix="sonar_mast3r_sim_") as tmp:
            gt = self.ground_truth(Path(tmp) / "gt" if out is not None else None)
            if acoustic is None:
                gt.sonar_poses = None
            if optical[0] is None:
                gt.camera_poses = None
            for name, ntu, op in zip(names, ntus, optical, strict=True):
                preset = name if name in PRESET_NTU and PRESET_NTU[name] == ntu else None
                ds = Dataset(
                    root=Path("."),
                    name=f"{self.config.name}_{name}",
                    acoustic=acoustic,
                    optical=op,
                    calibration=calib,
                    ground_truth=replace(gt),
                    metadata=self.metadata(ntu, preset),
                )
                if out is not None:
                    target = targets[name]
                    _write(ds, target, overwrite, progress)
                    if contact_sheet:
                        from sonar_mast3r.sim.contact import write_contact_sheet

                        write_contact_sheet(ds, target / "contact_sheet.png")
                result[name] = ds
        return result


def _write(ds: Dataset, target: Path, overwrite: bool, progress: bool) -> None:
    from sonar_mast3r.io.native import write_native

    write_native(ds, target, overwrite=overwrite, progress=progress)
    ds.root = target
    gt = ds.ground_truth
    if gt is not None:
        if gt.scene_mesh_path is not None:
            gt.scene_mesh_path = target / "gt" / f"scene{Path(gt.scene_mesh_path).suffix}"
        gt.objects = [
            replace(o, mesh_path=target / "gt" / "objects" / f"{o.name}.ply")
            if o.mesh_path is not None
            else o
            for o in gt.objects
        ]


def level_name(ntu: float) -> str:
    """Preset letter of a paper NTU value, else ``"ntu<value>"``."""
    for k, v in PRESET_NTU.items():
        if abs(v - ntu) < 1e-9:
            return k
    return f"ntu{ntu:g}"


def simulate(
    config: SimConfig,
    out: str | Path | None = None,
    *,
    overwrite: bool = False,
    progress: bool = False,
    contact_sheet: bool = True,
) -> Dataset:
    """Simulate one dataset at ``config.water.ntu``; write it as a native dataset to ``out``
    (with ``contact_sheet.png``) when given. Same config and seed -> same bytes."""
    ntu = config.water.ntu
    name = level_name(ntu)
    sim = Simulator(config)
    target = {name: Path(out)} if out is not None else None
    return sim.datasets(
        {name: ntu}, target, overwrite=overwrite, progress=progress, contact_sheet=contact_sheet
    )[name]


def simulate_turbidity_sweep(
    config: SimConfig,
    levels: Mapping[str, float] | Sequence[str] | None = None,
    out: str | Path | None = None,
    *,
    overwrite: bool = False,
    progress: bool = False,
    contact_sheet: bool = True,
) -> dict[str, Dataset]:
    """Datasets at several turbidities (default: presets A..H) from one geometry pass.

    ``levels``: preset letters (``["A", "H"]``) or a mapping name -> NTU. With ``out``, each
    is written to ``out/<name>``. Frames, poses and sonar are identical across levels; only
    the camera images differ (and ``metadata["ntu"]``).
    """
    if levels is None:
        levels = dict(PRESET_NTU)
    elif not isinstance(levels, Mapping):
        from sonar_mast3r.sim.config import preset_ntu

        levels = {str(k).upper(): preset_ntu(str(k)) for k in levels}
    return Simulator(config).datasets(
        dict(levels),
        Path(out) if out is not None else None,
        overwrite=overwrite,
        progress=progress,
        contact_sheet=contact_sheet,
    )
