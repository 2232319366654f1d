"""``sonar-mast3r demo``: the whole job on an embedded default, in a few minutes on a CPU.

1. simulate a small tank scene (three objects, the paper's sweep and object-centric passes at
   a reduced camera rate) with exact ground truth (:mod:`sonar_mast3r.sim`);
2. carve the acoustic occupancy grid from the sweep (:mod:`sonar_mast3r.acoustic.carve`,
   5 cm voxels as in the paper);
3. run the Sonar-MASt3R fusion on the camera pass (:mod:`sonar_mast3r.fusion`): the classical
   stereo backend, or MASt3R when a checkpoint is given / ``$SONAR_MAST3R_CHECKPOINT`` is set;
4. evaluate against the ground truth (:mod:`sonar_mast3r.eval.evaluate`), print the object
   table and write ``metrics.json``, ``report.md`` and figures.

Everything lands in the output folder (default ``./demo-output``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

#: Objects of the demo scene: three sizes and shapes (0.12-0.40 m).
DEMO_OBJECTS = ("brick", "mug", "cinder_block")


class DemoConfig(BaseModel):
    """What the demo simulates and runs."""

    backend: Literal["auto", "stereo", "mast3r"] = "auto"
    checkpoint: Path | None = None
    stereo_config: str | None = Field(
        None, description="stereo backend YAML or preset name (None: the packaged stereo.yaml)"
    )
    ntu: float = Field(2.61, ge=0, description="turbidity of the simulated water (preset C)")
    seed: int = 0
    device: str = "auto"
    objects: tuple[str, ...] = DEMO_OBJECTS
    camera_rate_hz: float = Field(3.0, gt=0, description="camera frames per second simulated")
    sonar_frames: int = Field(120, gt=0)
    sim_preset: str = "tiny"
    fusion_preset: str | None = Field(
        None,
        description="fusion YAML or preset name (None: fusion_stereo for stereo, fusion for "
        "MASt3R)",
    )
    rrd: bool = Field(True, description="record the run for the rerun viewer (recording.rrd)")
    reuse_dataset: bool = Field(
        False, description="load OUT/dataset when it exists instead of simulating again"
    )


#: Acoustic grid of the simulated tank: the workspace ROI of spec-simulator §7.2 (where the
#: objects and the camera's view are), as an OASIS folder publishes its grid. The default grid
#: (the sonar's whole reach) also carves the wall, the space behind it and the water next to the
#: sonar, whose spurious voxels would shorten the acoustic depth the fusion scales with.
SIM_GRID_ORIGIN = (-0.45, -0.7, -0.1)
SIM_GRID_SIZE = (1.3, 1.4, 0.7)


def carve_config(device) -> object:
    """The packaged acoustic preset (OASIS exact mode, the paper's 5 cm voxels) on the
    simulated tank's workspace grid."""
    from sonar_mast3r.acoustic.carve import CarveConfig

    return CarveConfig.preset(
        "acoustic",
        device=str(device),
        grid_origin=list(SIM_GRID_ORIGIN),
        grid_size=list(SIM_GRID_SIZE),
    )


def sim_config(cfg: DemoConfig, ntu: float | None = None, preset: str | None = None):
    """The simulator configuration of the demo scene."""
    from sonar_mast3r.sim import load_config

    objs = list(cfg.objects)
    return load_config(
        preset or cfg.sim_preset,
        **{
            "seed": cfg.seed,
            "camera_frames": None,
            "sonar_frames": cfg.sonar_frames,
            "water.ntu": float(cfg.ntu if ntu is None else ntu),
            "scene.objects": objs,
            "trajectory.object_centric.objects": objs,
            "timing.rate_hz": cfg.camera_rate_hz,
        },
    )


def resolve_backend(backend: str, checkpoint: Path | None) -> tuple[str, Path | None]:
    """``auto`` -> ``mast3r`` when a checkpoint is configured, else ``stereo``."""
    ckpt = checkpoint
    if ckpt is None and os.environ.get("SONAR_MAST3R_CHECKPOINT"):
        ckpt = Path(os.environ["SONAR_MAST3R_CHECKPOINT"])
    if backend == "auto":
        backend = "mast3r" if ckpt is not None else "stereo"
    if backend == "mast3r" and ckpt is None:
        from sonar_mast3r.errors import ConfigError

        raise ConfigError("--backend mast3r needs --checkpoint PATH (or $SONAR_MAST3R_CHECKPOINT)")
    return backend, ckpt


def make_backend(
    backend: str, checkpoint: Path | None, device, stereo_config: str | Path | None = None
):
    """The pointmap backend (the ``run`` command's choice: stereo, or MASt3R weights)."""
    from sonar_mast3r.cli.run import build_backend

    return build_backend(backend, checkpoint, str(device), stereo_config)


def check_stereo_config(backend: str, stereo_config: str | Path | None) -> None:
    """Read the stereo backend's config now, so that a bad file or a stereo config given to
    MASt3R fails before minutes of simulation, not after (:class:`ConfigError`)."""
    from sonar_mast3r.errors import ConfigError
    from sonar_mast3r.models.stereo import load_stereo_config

    if backend == "stereo":
        load_stereo_config(stereo_config)
    elif stereo_config is not None:
        raise ConfigError(f"a stereo config ({stereo_config}) applies to the stereo backend only")


def default_fusion_preset(backend: str) -> str:
    """The fusion owner's preset for a backend (thresholds calibrated per confidence scale)."""
    return "fusion_stereo" if backend == "stereo" else "fusion"


def check_fusion_config(preset: str | Path) -> None:
    """Read the fusion config (a YAML path or a packaged preset name) now, so that a missing
    file or a bad key fails before minutes of simulation (:class:`ConfigError`)."""
    from sonar_mast3r.fusion.config import load_fusion_config

    load_fusion_config(preset)


def fusion_config_file(
    out_dir: Path, backend: str, preset: str | Path, width: int, height: int
) -> str:
    """The fusion config to run (``preset``: a YAML path or a packaged preset name), as a YAML
    file in ``out_dir``: ``preset`` itself, except that the classical backend works at the
    camera's own resolution (MASt3R needs 512x384; stereo gains nothing from upsampling a
    smaller image), so the file written inherits ``preset`` and sets ``rectify`` to it."""
    from sonar_mast3r.fusion.config import resolve_fusion_config

    source = resolve_fusion_config(preset)
    if backend != "stereo":
        return str(preset)
    import yaml

    from sonar_mast3r.io.atomic import write_text

    path = Path(out_dir) / "fusion_demo.yaml"
    body = {"inherit": str(source), "rectify": {"width": width, "height": height}}
    write_text(path, yaml.safe_dump(body, sort_keys=False))
    return str(path)


def run_fusion(
    dataset,
    grid_path: Path,
    out_dir: Path,
    *,
    backend: str,
    checkpoint: Path | None,
    device,
    stereo_config: str | Path | None = None,
    fusion_preset: str | None = "fusion_realtime_cpu",
    rrd: Path | None = None,
    progress: bool = True,
) -> dict:
    """Sonar-MASt3R on ``dataset`` (a native dataset on disk) with the acoustic grid at
    ``grid_path``, through the ``run`` command's own code path; writes the run directory
    (plus ``rrd`` when given) and returns its ``run.json``."""
    from sonar_mast3r.cli.run import execute

    return execute(
        Path(dataset.root),
        out=Path(out_dir),
        backend=backend,
        checkpoint=checkpoint,
        stereo_config=stereo_config,
        acoustic=Path(grid_path),
        config=fusion_preset,
        viz=f"rrd:{rrd}" if rrd is not None else None,
        device=str(device),
        progress=progress,
    )


def run_demo(cfg: DemoConfig, out: str | Path) -> dict:
    """Run the demo into ``out``; returns a summary (paths, timings, headline figures)."""
    import numpy as np
    from rich.console import Console

    from sonar_mast3r.acoustic.carve import carve
    from sonar_mast3r.cli.evaluate import print_size_table
    from sonar_mast3r.eval.evaluate import EvalConfig, PreparedGroundTruth, evaluate_run
    from sonar_mast3r.eval.report import write_report
    from sonar_mast3r.eval.rundir import load_run
    from sonar_mast3r.io.atomic import write_json
    from sonar_mast3r.runtime import resolve_device
    from sonar_mast3r.sim import simulate

    console = Console()
    out = Path(out)
    backend, ckpt = resolve_backend(cfg.backend, cfg.checkpoint)
    check_stereo_config(backend, cfg.stereo_config)
    check_fusion_config(cfg.fusion_preset or default_fusion_preset(backend))
    device = resolve_device(cfg.device)  # a bad device fails before anything is written
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    t_all = time.perf_counter()

    console.rule("[bold]1/4 simulating the tank")
    t = time.perf_counter()
    if cfg.reuse_dataset and (out / "dataset" / "meta.json").is_file():
        from sonar_mast3r.io import load_dataset

        ds = load_dataset(out / "dataset")
    else:
        ds = simulate(sim_config(cfg), out / "dataset", overwrite=True, progress=True)
    times["simulate"] = time.perf_counter() - t
    console.print(
        f"{len(ds.acoustic.frames)} sonar pings, {len(ds.optical.frames)} camera frames, "
        f"{cfg.ntu} NTU, objects: {', '.join(cfg.objects)}"
    )

    console.rule("[bold]2/4 acoustic reconstruction (OASIS carving, 5 cm voxels)")
    t = time.perf_counter()
    res = carve(ds.acoustic, carve_config(device), progress=True)
    grid = res.grid
    (out / "acoustic").mkdir(exist_ok=True)
    grid.save(out / "acoustic" / "occupancy.npz")
    write_json(out / "acoustic" / "acoustic_stats.json", res.stats())
    times["acoustic"] = time.perf_counter() - t
    console.print(f"{int(grid.occupied.sum())} occupied voxels from {res.frames_used} frames")

    console.rule(f"[bold]3/4 fusion ({backend} backend)")
    t = time.perf_counter()
    rrd = out / "run" / "recording.rrd" if cfg.rrd else None
    (out / "run").mkdir(exist_ok=True)
    run_fusion(
        ds,
        out / "acoustic" / "occupancy.npz",
        out / "run",
        backend=backend,
        checkpoint=ckpt,
        device=device,
        stereo_config=cfg.stereo_config,  # checked above: None unless the backend is stereo
        fusion_preset=fusion_config_file(
            out,
            backend,
            cfg.fusion_preset or default_fusion_preset(backend),
            ds.optical.camera.width,
            ds.optical.camera.height,
        ),
        rrd=rrd,
    )
    times["fusion"] = time.perf_counter() - t

    console.rule("[bold]4/4 evaluation against ground truth")
    t = time.perf_counter()
    prepared = PreparedGroundTruth.from_dataset(ds, EvalConfig())
    ev = evaluate_run(load_run(out / "run"), ds, prepared=prepared)
    ev.write(out / "metrics.json")
    write_report(ev, ds.ground_truth.objects, out, title="Sonar-MASt3R demo")
    times["evaluate"] = time.perf_counter() - t
    times["total"] = time.perf_counter() - t_all
    print_size_table(ev, console)
    n_pts = 0 if ev.points_eval is None else len(ev.points_eval)
    summary = {
        "out": str(out),
        "backend": backend,
        "ntu": cfg.ntu,
        "seconds": {k: round(v, 1) for k, v in times.items()},
        "mean_size_error_pct": ev.mean_size_error_pct,
        "scale_bias_pct": ev.scale_bias_pct,
        "chamfer_m": None if ev.scene is None else ev.scene.chamfer_l1,
        "points_scored": n_pts,
    }
    write_json(
        out / "demo_summary.json",
        {
            k: (None if isinstance(v, float) and not np.isfinite(v) else v)
            for k, v in summary.items()
        },
    )
    console.print(
        f"wrote {out}/run/reconstruction.ply, {out}/report.md, {out}/metrics.json "
        f"in {times['total']:.0f} s ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in times.items() if k != "total")
        + ")"
    )
    return summary
