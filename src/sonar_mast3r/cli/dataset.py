"""``sonar-mast3r info`` / ``validate`` / ``convert``: look into, check and convert datasets."""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any

import typer

_DATASET_HELP = (
    "Dataset: a native folder (meta.json), an OASIS folder (son_poses.pkl) or a ROS recording."
)


def register(app: typer.Typer) -> None:
    """Add the ``info``, ``validate`` and ``convert`` commands to ``app``."""
    for name, fn in (("info", info), ("validate", validate), ("convert", convert)):
        app.command(name, help=_flow(fn.__doc__ or ""))(fn)


def _flow(doc: str) -> str:
    """Docstring -> help text: paragraphs kept, line breaks inside a paragraph joined."""
    paragraphs = inspect.cleandoc(doc).split("\n\n")
    return "\n\n".join(" ".join(p.split()) for p in paragraphs)


def info(
    dataset: Path = typer.Argument(..., help=_DATASET_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON to stdout."),
    max_frames: int | None = typer.Option(
        None,
        min=0,
        help="Read only the first N frames of each sensor (OASIS: of the sonar pass, its few "
        "camera frames are all read; ROS: N >= 1).",
    ),
) -> None:
    """Summarise a dataset: frames, sonar, camera, time span, trajectory, ground truth.

    Prints the passes with their frame counts, the sonar geometry, the camera model, time
    span and trajectory extent, calibration, ground truth and metadata. Reads DATASET (any
    supported layout, detected automatically); writes nothing.
    """
    from rich.console import Console

    from sonar_mast3r.io.loader import detect_layout, load_dataset, reader_options
    from sonar_mast3r.io.summary import summarize

    layout = detect_layout(dataset)
    kwargs = reader_options(layout, max_frames=max_frames)
    ds = load_dataset(dataset, progress=not as_json, **kwargs)
    summary = summarize(ds, layout)
    if as_json:
        typer.echo(json.dumps(summary, indent=2, default=str))
        return
    _print_summary(Console(), summary)


def validate(
    dataset: Path = typer.Argument(..., help=_DATASET_HELP),
    strict: bool = typer.Option(False, "--strict", help="Exit with status 1 on warnings too."),
    meshes: bool = typer.Option(
        True, "--meshes/--no-meshes", help="Also parse the ground-truth meshes (trimesh)."
    ),
) -> None:
    """Check a dataset completely and report the first problem or any warnings.

    Every file is read and validated (shapes, dtypes, finite values, rigid poses, increasing
    timestamps, format version), then soft checks run (empty passes, all-black frames, time
    gaps, unreadable meshes). Reads DATASET; writes nothing. Exit status: 0 = valid,
    2 = invalid (the error names the file and the problem), 1 = warnings with --strict.
    """
    from rich.console import Console
    from rich.markup import escape

    from sonar_mast3r.io.loader import detect_layout, load_dataset
    from sonar_mast3r.io.summary import check_dataset

    console = Console()
    layout = detect_layout(dataset)
    ds = load_dataset(dataset, progress=True)
    warnings = check_dataset(ds, parse_meshes=meshes)
    n_s = len(ds.acoustic.frames) if ds.acoustic else 0
    n_c = len(ds.optical.frames) if ds.optical else 0
    for w in warnings:
        console.print(f"[yellow]warning:[/] {escape(str(w))}", highlight=False)
    console.print(
        f"[bold green]valid[/] {layout} dataset {escape(repr(ds.name))}: {n_s} sonar frames, "
        f"{n_c} camera frames{', ground truth' if ds.ground_truth else ''}"
        f"{f', {len(warnings)} warning(s)' if warnings else ''}",
        highlight=False,
    )
    if warnings and strict:
        raise typer.Exit(1)


def convert(
    dataset: Path = typer.Argument(..., help=_DATASET_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="Native dataset folder to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
    jpg: bool = typer.Option(False, "--jpg", help="Store camera images as JPEG (lossy)."),
    max_frames: int | None = typer.Option(
        None,
        min=0,
        help="Keep only the first N frames of each sensor (OASIS: of the sonar pass, its few "
        "camera frames are all kept; ROS: N >= 1).",
    ),
) -> None:
    """Convert a dataset of any layout (e.g. an OASIS folder) to the native format.

    Reads DATASET; writes the native dataset folder --out (meta.json, acoustic/, optical/,
    gt/; see docs/dataset-format.md), atomically. ROS recordings have more options in
    `sonar-mast3r import`.
    """
    from rich.console import Console

    from sonar_mast3r.io.loader import detect_layout, load_dataset, reader_options
    from sonar_mast3r.io.native import check_target, write_native

    check_target(out, overwrite)  # before the read, not after it
    layout = detect_layout(dataset)
    kwargs = reader_options(layout, max_frames=max_frames)
    ds = load_dataset(dataset, progress=True, **kwargs)
    write_native(ds, out, overwrite=overwrite, image_format="jpg" if jpg else "png", progress=True)
    n_s = len(ds.acoustic.frames) if ds.acoustic else 0
    n_c = len(ds.optical.frames) if ds.optical else 0
    Console().print(
        f"wrote {out}: {n_s} sonar frames, {n_c} camera frames (from {layout} {dataset})",
        highlight=False,
        markup=False,
    )


def _print_summary(console: Any, s: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title=f"{s['name']} ({s['layout']})", show_header=False, title_justify="left")
    table.add_column("key", style="bold")
    table.add_column("value")
    table.add_row("root", s["root"])
    if "acoustic" in s:
        a, g = s["acoustic"], s["acoustic"]["geometry"]
        table.add_row("sonar frames", str(a["frames"]))
        table.add_row(
            "sonar",
            f"{g['model']}, {g['n_beams']} beams x {g['n_ranges']} ranges, "
            f"{g['range_m'][0]:g}-{g['range_m'][1]:g} m, {g['azimuth_fov_deg']:.1f} x "
            f"{g['elevation_aperture_deg']:.1f} deg, {_mhz(g['frequency_hz'])}",
        )
        table.add_row(
            "sonar images",
            f"{g['layout']} {g['image_shape'][1]}x{g['image_shape'][0]} {a['image_dtype']}"
            f"{' (mirrored)' if g['cartesian_mirrored'] else ''}, "
            f"mean intensity {_fmt(a['mean_intensity'])}",
        )
        table.add_row("sonar trajectory", _traj(a))
    if "optical" in s:
        o, c = s["optical"], s["optical"]["camera"]
        table.add_row("camera frames", f"{o['frames']} ({o['depth_frames']} with depth)")
        k = f", k={c['k']}" if "k" in c else ""
        table.add_row(
            "camera",
            f"{c['model']} {c['size'][0]}x{c['size'][1]}, fx={c['fx']:.2f} fy={c['fy']:.2f} "
            f"cx={c['cx']:.2f} cy={c['cy']:.2f}{k}",
        )
        table.add_row("camera trajectory", _traj(o))
    cal = [k for k, v in s["calibration"].items() if v]
    table.add_row("calibration", ", ".join(cal) if cal else "none")
    gt = s.get("ground_truth")
    if gt:
        parts = []
        if gt["scene_mesh"]:
            parts.append("scene mesh")
        if gt["objects"]:
            parts.append(
                "objects: " + ", ".join(f"{o['name']} {o['size_m']:.3f} m" for o in gt["objects"])
            )
        if gt["occupancy"]:
            occ = gt["occupancy"]
            parts.append(
                f"occupancy {'x'.join(map(str, occ['shape']))} @ {occ['voxel_size_m']:g} m"
            )
        if gt["true_sonar_poses"] or gt["true_camera_poses"]:
            parts.append("true poses")
        table.add_row("ground truth", "; ".join(parts) or "empty")
    for key, value in s["metadata"].items():
        text = json.dumps(value, default=str) if isinstance(value, dict | list) else str(value)
        table.add_row(f"metadata.{key}", text)
    console.print(table)


def _traj(p: dict[str, Any]) -> str:
    if p["time_s"] is None:
        return "no frames"
    rate = f" ({p['rate_hz']:.1f} Hz)" if p.get("rate_hz") else ""
    return (
        f"t {p['time_s'][0]:.2f}-{p['time_s'][1]:.2f} s{rate}, position "
        f"{p['position_min_m']} .. {p['position_max_m']} m, path {p['path_m']:.2f} m"
    )


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def _mhz(hz: float | None) -> str:
    return "frequency not recorded" if hz is None else f"{hz / 1e6:g} MHz"
