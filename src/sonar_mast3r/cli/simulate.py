"""``sonar-mast3r simulate``: synthetic opti-acoustic tank datasets with exact ground truth."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import typer

from sonar_mast3r.errors import ConfigError


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to ``app``."""
    doc = inspect.cleandoc(simulate.__doc__ or "").split("\n\n")
    app.command("simulate", help="\n\n".join(" ".join(p.split()) for p in doc))(simulate)


def _parse_resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ConfigError(f"--resolution must look like 512x384, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _parse_value(text: str):
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def simulate(
    out: Path = typer.Option(..., "--out", "-o", help="Dataset folder to create."),
    preset: str | None = typer.Option(
        None, "--preset", help="Paper turbidity preset A..H (0.5 .. 12.39 NTU), or 'all'."
    ),
    ntu: float | None = typer.Option(None, "--ntu", min=0.0, help="Any turbidity in NTU."),
    seed: int | None = typer.Option(
        None, "--seed", help="Random seed: same seed, same bytes (default: the config's, 0)."
    ),
    camera_frames: int | None = typer.Option(
        None,
        "--camera-frames",
        min=0,
        help="Camera frames (default: the config's; the whole tour at 10 Hz).",
    ),
    sonar_frames: int | None = typer.Option(
        None,
        "--sonar-frames",
        min=0,
        help="Sonar pings (default: the config's; the 20 s sweep at 10 Hz).",
    ),
    resolution: str | None = typer.Option(
        None, "--resolution", help="Camera image WxH (default: the config's, 512x384)."
    ),
    layout: str | None = typer.Option(
        None, "--layout", help="Object layout: default | random (default: the config's)."
    ),
    config: str | None = typer.Option(
        None, "--config", help="Simulator YAML (a file, or a packaged name: default, tiny)."
    ),
    set_: list[str] = typer.Option(
        [], "--set", help="Override a config key, e.g. --set sonar.el_rays=32 (repeatable)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset."),
) -> None:
    """Simulate a tank dataset: sonar sweep, fisheye camera pass and ground truth.

    Builds the 2.1 m tank with the paper's ten objects, renders a fast sonar sweep (Oculus
    M3000d polar images) and a slow object-centric camera pass at the chosen turbidity, with
    manipulator pose noise, and writes a native dataset to OUT: frames with measured poses,
    ground truth (meshes, object boxes and sizes, occupancy, true poses, per-frame depth) and
    contact_sheet.png. With --preset all, the eight presets are written to OUT/A .. OUT/H
    from one geometry pass (only the camera shading differs). Reads only the optional
    --config file.
    """
    from rich.console import Console

    from sonar_mast3r.sim.config import PRESET_NTU, load_config, preset_ntu
    from sonar_mast3r.sim.simulate import level_name, simulate_turbidity_sweep
    from sonar_mast3r.sim.simulate import simulate as run

    if (preset is None) == (ntu is None):
        raise ConfigError("give exactly one of --preset A..H (or 'all') and --ntu X")
    if layout not in (None, "default", "random"):
        raise ConfigError(f"--layout must be 'default' or 'random', got {layout!r}")
    # only what was given overrides the --config file
    given = {"seed": seed, "scene.layout": layout}
    given |= {"camera_frames": camera_frames, "sonar_frames": sonar_frames}
    updates: dict = {k: v for k, v in given.items() if v is not None}
    if resolution is not None:
        updates["camera.width"], updates["camera.height"] = _parse_resolution(resolution)
    for item in set_:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        k, v = item.split("=", 1)
        updates[k.strip()] = _parse_value(v)
    sweep = preset is not None and preset.strip().lower() == "all"
    level = None if sweep else (preset_ntu(preset) if preset is not None else float(ntu))
    if level is not None:
        updates["water.ntu"] = level
    cfg = load_config(config, **updates)
    console = Console(stderr=True)
    if sweep:
        if (out / "meta.json").is_file():
            raise ConfigError(
                f"{out} is a dataset: --preset all writes OUT/A .. OUT/H, give a new folder"
            )
        result = simulate_turbidity_sweep(
            cfg, dict(PRESET_NTU), out, overwrite=overwrite, progress=True
        )
        for name, ds in result.items():
            console.print(f"wrote {ds.root}  ({name}, {ds.metadata['ntu']:g} NTU)", markup=False)
        return
    ds = run(cfg, out, overwrite=overwrite, progress=True)
    n_s = len(ds.acoustic.frames) if ds.acoustic else 0
    n_c = len(ds.optical.frames) if ds.optical else 0
    console.print(
        f"wrote {ds.root}: {n_s} sonar pings, {n_c} camera frames, "
        f"{level_name(cfg.water.ntu)} = {cfg.water.ntu:g} NTU, seed {cfg.seed}; "
        f"contact sheet {Path(ds.root) / 'contact_sheet.png'}",
        markup=False,
    )
