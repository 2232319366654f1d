"""``sonar-mast3r run``: the Sonar-MASt3R fusion pipeline on a dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

_DATASET_HELP = (
    "Dataset with an optical pass (native folder, OASIS folder or ROS recording); its acoustic "
    "pass is carved unless --acoustic is given."
)


def register(app: typer.Typer) -> None:
    """Add the ``run`` command to ``app``."""
    app.command("run")(run)


def build_backend(
    name: str, checkpoint: Path | None, device: str, stereo_config: str | Path | None = None
) -> Any:
    """The pointmap backend named on the command line (``mast3r`` or ``stereo``).

    ``stereo_config``: the stereo backend's YAML file or packaged preset name (``stereo``,
    ``stereo_fast``); None reads the packaged ``stereo.yaml``.
    """
    from sonar_mast3r.errors import ConfigError

    if name == "mast3r":
        if stereo_config is not None:
            raise ConfigError("--stereo-config applies to the stereo backend, not mast3r")
        if checkpoint is None:
            raise ConfigError(
                "--backend mast3r needs --checkpoint PATH (MASt3R weights are not shipped; "
                "see `sonar-mast3r checkpoint --help`), or use --backend stereo"
            )
        from sonar_mast3r.models.mast3r import Mast3rBackend

        return Mast3rBackend.from_checkpoint(checkpoint, device=device)
    if name == "stereo":
        from sonar_mast3r.models.stereo import load_stereo_config

        return load_stereo_config(stereo_config).setup(device=device)
    raise ConfigError(f"--backend must be 'mast3r' or 'stereo', got {name!r}")


def acoustic_grid(dataset: Any, acoustic: Path | None, device: str, progress: bool) -> Any:
    """The occupancy grid V: read from ``acoustic`` or carved from the dataset's sonar pass."""
    from sonar_mast3r.errors import DatasetError
    from sonar_mast3r.io.grid import OccupancyGrid

    if acoustic is not None:
        return OccupancyGrid.load(acoustic)
    if dataset.acoustic is None or not dataset.acoustic.frames:
        raise DatasetError(
            dataset.root,
            "no acoustic pass to carve; pass --acoustic DIR from `sonar-mast3r acoustic`",
        )
    from sonar_mast3r.acoustic.carve import CarveConfig, carve

    return carve(dataset.acoustic, CarveConfig(device=device), progress=progress).grid


def execute(
    dataset: Path,
    *,
    out: Path,
    backend: str = "stereo",
    checkpoint: Path | None = None,
    stereo_config: str | Path | None = None,
    acoustic: Path | None = None,
    config: str | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    viz: str | None = None,
    device: str = "auto",
    max_frames: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """What ``run`` does, callable from Python; returns ``run.json``'s content."""
    import json
    import math
    import time

    from sonar_mast3r.errors import ConfigError, DatasetError
    from sonar_mast3r.fusion.config import load_fusion_config
    from sonar_mast3r.fusion.outputs import write_outputs
    from sonar_mast3r.fusion.pipeline import GridDepth, run_offline, run_realtime
    from sonar_mast3r.io.atomic import check_output_dir
    from sonar_mast3r.io.loader import load_dataset
    from sonar_mast3r.runtime import resolve_device

    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1 (or None for all), got {max_frames}")
    if not (math.isfinite(speed) and speed > 0):
        raise ConfigError(f"speed must be a positive, finite factor of real time, got {speed}")
    check_output_dir(out)
    dev = str(resolve_device(device))
    if viz:
        from sonar_mast3r.viz.rerun import check_viz_spec

        check_viz_spec(viz)  # a typo fails before the dataset is read and carved
    # Confidence scales differ per backend, so does the calibrated preset (docs/fusion.md).
    cfg = load_fusion_config(config or ("fusion_stereo" if backend == "stereo" else "fusion"))
    ds = load_dataset(dataset)
    if ds.optical is None or not ds.optical.frames:
        raise DatasetError(dataset, "no camera frames (optical pass) to fuse")
    model = build_backend(backend, checkpoint, dev, stereo_config)  # its config errors first
    grid = acoustic_grid(ds, acoustic, dev, progress)
    observer = None
    if viz:
        from sonar_mast3r.viz.rerun import RerunObserver

        observer = RerunObserver.from_spec(viz, grid=grid)
    depth = GridDepth.from_config(grid, cfg.scale, device=dev)
    pipe = cfg.setup(model, depth, ds.optical.camera, device=dev)
    pipe.observer = observer
    frames = ds.optical.frames[:max_frames] if max_frames else ds.optical.frames
    t0 = time.perf_counter()
    if realtime:
        run_realtime(pipe, frames, speed=speed)
    else:
        run_offline(pipe, frames, progress=progress)
    wall = time.perf_counter() - t0
    extra = {
        "dataset": str(dataset),
        "acoustic": str(acoustic) if acoustic else "carved",
        "realtime": realtime,
        "speed": speed,
    }
    stereo_cfg = getattr(model, "config", None)
    if backend == "stereo" and hasattr(stereo_cfg, "model_dump"):
        extra["stereo"] = {"config": str(stereo_config or "stereo"), **stereo_cfg.model_dump()}
    if cfg.refine.enabled:
        fit = pipe.refine_depths(cfg.refine)
        if fit is not None:
            extra["depth_refine"] = {
                "pairs": fit.pairs,
                "median_residual_before": fit.residual_before,
                "median_residual_after": fit.residual_after,
            }
    # what point_cloud() does, with the points the free-space rule left out counted
    cloud, removed = pipe.drop_seen_through(pipe.point_cloud(free_space=False))
    if cfg.keyframes.free_space_margin is not None:
        extra["free_space"] = {"margin": cfg.keyframes.free_space_margin, "removed": removed}
    fallback = acoustic_fallback(cloud, pipe, grid, ds, cfg)
    paths = write_outputs(out, pipe, extra=extra, wall_s=wall, cloud=cloud, fallback=fallback)
    if observer is not None:
        observer.close()
    return json.loads(paths["run.json"].read_text())


def acoustic_fallback(cloud, pipe, grid, ds, cfg):
    """The acoustic points to write into the map (``cfg.fallback.mode == "acoustic"``), or
    None: the whole acoustic model when the optical map ``cloud`` (``pipe.point_cloud()``) is
    (nearly) empty (paper: the optics fail > 12 NTU), else its surface points farther than
    ``fill_distance`` from every optical point (what the camera did not see), less those a
    keyframe's confident depth reaches beyond by ``fill_free_margin`` (the camera saw through
    them: :meth:`Pipeline.seen_through`)."""
    import numpy as np

    from sonar_mast3r.fusion.outputs import AcousticPoints

    fb = cfg.fallback
    if fb.mode != "acoustic" or grid is None or not grid.occupied.any():
        return None
    optical = np.asarray(cloud[0])
    n = len(optical)
    mode = "fill" if n >= fb.min_points else "replace"
    if mode == "fill" and fb.fill_distance is None:
        return None
    from scipy.spatial import cKDTree

    from sonar_mast3r.eval.baselines import AcousticOnlyConfig, grid_surface_points, project_colors

    # only faces the sonar saw from free space (no underside of the floor, no grid border)
    pts = grid_surface_points(grid, fb.surface_spacing, observed_only=True)
    if mode == "fill":
        d = cKDTree(optical).query(pts, distance_upper_bound=fb.fill_distance, workers=-1)[0]
        pts = pts[d > fb.fill_distance]
        seen = 0
        if fb.fill_free_margin is not None and len(pts):
            through = pipe.seen_through(pts, fb.fill_free_margin)
            pts, seen = pts[~through], int(through.sum())
        if len(pts) == 0:
            return None
        reason = (
            f"{len(pts)} acoustic surface points farther than {fb.fill_distance:g} m from the "
            f"{n} optical points"
        )
        if seen:
            reason += f" ({seen} more left out: the camera saw through them)"
    else:
        modes = pipe.summary()["modes"]
        reason = f"optical map has {n} points (< {fb.min_points}); frame modes {modes}"
    ac = AcousticOnlyConfig(surface_spacing=fb.surface_spacing)
    cols, _ = project_colors(pts, ds.optical, ac, occluder_radius=grid.voxel_size)
    return AcousticPoints(pts.astype(np.float32), cols, mode, reason)


def run(
    dataset: Path = typer.Argument(..., help=_DATASET_HELP),
    out: Path = typer.Option(..., "--out", help="Run folder to write (created if needed)."),
    backend: str = typer.Option(
        "stereo", "--backend", help="mast3r (needs --checkpoint) or stereo."
    ),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="MASt3R weights (.pth or .safetensors) for --backend mast3r."
    ),
    stereo_config: str | None = typer.Option(
        None,
        "--stereo-config",
        help="Stereo backend YAML (or a packaged preset name: stereo, stereo_fast, stereo_turbid); "
        "default: the packaged stereo.yaml.",
    ),
    acoustic: Path | None = typer.Option(
        None,
        "--acoustic",
        help="Folder with occupancy.npz from `sonar-mast3r acoustic` "
        "(default: carve the dataset's sonar pass first).",
    ),
    config: str | None = typer.Option(
        None,
        "--config",
        help="Fusion YAML (or a packaged preset name: fusion, fusion_realtime_cpu, "
        "fusion_stereo); default: fusion_stereo with --backend stereo, else fusion.",
    ),
    realtime: bool = typer.Option(
        False,
        "--realtime",
        help="Replay at sensor rate and drop frames the pipeline cannot "
        "keep up with (default: offline, every frame).",
    ),
    speed: float = typer.Option(1.0, "--speed", min=0.01, help="Replay speed for --realtime."),
    viz: str | None = typer.Option(
        None, "--viz", help="'rerun' (live viewer) or 'rrd:FILE' (record a .rrd headless)."
    ),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto."),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="First N frames only."),
) -> None:
    """Fuse the camera frames of DATASET with the acoustic map into a metric reconstruction.

    Reads DATASET (camera frames + arm poses; the sonar pass unless --acoustic) and, for
    --backend mast3r, the --checkpoint weights. Writes into OUT: reconstruction.ply (metric
    coloured points), keyframes.npz (poses, scales, pointmaps, confidences, colours),
    trajectory.tum (keyframe poses), frames.jsonl (one line per frame: mode, alpha_match,
    alpha_unique, s_m, s_p, RANSAC inlier ratio, ms per stage) and run.json (config, versions,
    totals, frames/s). All files are written atomically.
    """
    from rich.console import Console

    run_json = execute(
        dataset,
        out=out,
        backend=backend,
        checkpoint=checkpoint,
        stereo_config=stereo_config,
        acoustic=acoustic,
        config=config,
        realtime=realtime,
        speed=speed,
        viz=viz,
        device=device,
        max_frames=max_frames,
    )
    t = run_json["totals"]
    fps = run_json["frames_per_second"]
    Console().print(
        f"{t['frames']} frames ({t['modes']}), {t['keyframes']} keyframes in "
        f"{len(t['components'])} component(s), {t['points']} points, "
        f"{fps:.2f} frames/s -> {out}"
        if fps
        else f"{t['frames']} frames -> {out}",
        highlight=False,
        markup=False,
    )
