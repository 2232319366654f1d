"""``sonar-mast3r acoustic`` and ``render-depth``: acoustic carving and acoustic depth images."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

_DATASET_HELP = (
    "Dataset: a native folder (meta.json), an OASIS folder (son_poses.pkl) or a ROS recording."
)


def register(app: typer.Typer) -> None:
    """Add the ``acoustic`` and ``render-depth`` commands to ``app``."""
    app.command("acoustic")(acoustic)
    app.command("render-depth")(render_depth_cmd)


def acoustic(
    dataset: Path = typer.Argument(..., help=_DATASET_HELP),
    out: Path = typer.Option(..., "--out", help="Output folder (created if needed)."),
    mode: str | None = typer.Option(
        None,
        "--mode",
        help="exact (frustum-exact, any voxel size; the default) or reference (published "
        "OASIS, voxel = 10 range bins).",
    ),
    voxel_size: float | None = typer.Option(
        None,
        "--voxel-size",
        help="Voxel edge in metres (exact: default 0.05; reference: a "
        "multiple of the range bin, default 10 bins).",
    ),
    device: str | None = typer.Option(
        None, "--device", help="cpu (default), cuda, cuda:N or auto."
    ),
    config: str | None = typer.Option(
        None,
        "--config",
        help="YAML carving config, or a packaged preset name (acoustic, acoustic_fine, "
        "acoustic_reference); command-line options override it.",
    ),
    mesh_format: str = typer.Option("ply", "--mesh-format", help="ply, obj or glb."),
    max_frames: int | None = typer.Option(
        None, "--max-frames", min=1, help="Carve only the first N sonar frames."
    ),
) -> None:
    """Carve the sonar frames of DATASET into an occupancy grid (OASIS space carving).

    Reads the acoustic pass (images + sonar poses) of DATASET. Writes OUT/occupancy.npz
    (occupied, obs_count, occ_count, origin, voxel_size), OUT/acoustic_mesh.FMT
    (marching cubes at iso 0.5) and OUT/acoustic_stats.json (frames_total, frames_used,
    carve_seconds, frames_per_second of the carving alone, voxel_size, mode, device, ...).
    On an OASIS folder the published grid (origin, extent) and parameters are used.
    """
    from sonar_mast3r.acoustic.carve import CarveConfig
    from sonar_mast3r.acoustic.mesh import MESH_FORMATS, export_mesh, grid_to_mesh
    from sonar_mast3r.errors import ConfigError, DatasetError, validation_problems
    from sonar_mast3r.io.atomic import check_output_dir, staged_outputs, write_json
    from sonar_mast3r.io.loader import detect_layout, load_dataset, reader_options
    from sonar_mast3r.runtime import resolve_device

    if mode is not None and mode not in ("exact", "reference"):
        raise ConfigError(f"--mode must be 'exact' or 'reference', got {mode!r}")
    if mesh_format not in MESH_FORMATS:
        raise ConfigError(f"--mesh-format must be one of {MESH_FORMATS}, got {mesh_format!r}")
    # everything that can fail on the options fails before the (long) read
    check_output_dir(out)
    file_cfg = CarveConfig.from_yaml(config) if config is not None else None
    if voxel_size is not None:
        try:
            CarveConfig(voxel_size=voxel_size)
        except ValueError as exc:  # pydantic's ValidationError
            raise ConfigError(f"--voxel-size {voxel_size}: {validation_problems(exc)}") from None
    if device is not None:
        resolve_device(device)
    layout = detect_layout(dataset)
    kwargs = reader_options(layout, max_frames=max_frames, camera=False)
    ds = load_dataset(dataset, progress=True, **kwargs)
    if ds.acoustic is None or not ds.acoustic.frames:
        raise DatasetError(dataset, "the dataset has no acoustic pass (sonar frames) to carve")
    overrides: dict[str, Any] = {}
    if file_cfg is not None:  # file values override the dataset's published parameters
        overrides.update(file_cfg.model_dump(exclude_unset=True))
    for key, value in (("mode", mode), ("device", device), ("voxel_size", voxel_size)):
        if value is not None:
            overrides[key] = value
    cfg = CarveConfig.for_dataset_metadata(ds.metadata, **overrides)
    result = cfg.setup().carve(ds.acoustic, progress=True)
    mesh = grid_to_mesh(result.grid)
    stats = result.stats()
    stats["dataset"] = str(dataset)
    stats["mesh_faces"] = len(mesh.faces)
    with staged_outputs(out) as stage:  # the three files replace an earlier run's together
        result.grid.save(stage("occupancy.npz"))
        export_mesh(mesh, stage(f"acoustic_mesh.{mesh_format}"))
        write_json(stage("acoustic_stats.json"), stats)
    typer.echo(
        f"{result.mode}: {result.frames_used}/{result.frames_total} frames in "
        f"{result.carve_seconds:.2f} s ({result.frames_per_second:.1f} frames/s, {result.device}); "
        f"{stats['occupied_voxels']} occupied voxels of {stats['grid_shape']} at "
        f"{result.grid.voxel_size:.4f} m -> {out}"
    )


def render_depth_cmd(
    dataset: Path = typer.Argument(..., help=_DATASET_HELP),
    acoustic_dir: Path = typer.Option(
        ..., "--acoustic", help="Folder with occupancy.npz (output of `sonar-mast3r acoustic`)."
    ),
    out: Path = typer.Option(..., "--out", help="Output folder (created if needed)."),
    subvoxel: bool = typer.Option(False, "--subvoxel", help="Sub-voxel depth refinement."),
    z_depth: bool = typer.Option(False, "--z-depth", help="Write z-depth instead of ray length."),
    max_range: float | None = typer.Option(None, "--max-range", help="Ignore hits beyond (m)."),
    scale: float = typer.Option(
        1.0, "--scale", min=0.01, max=1.0, help="Render at this fraction of the image size."
    ),
    device: str | None = typer.Option(
        None, "--device", help="cpu (default), cuda, cuda:N or auto."
    ),
) -> None:
    """Render the acoustic depth image at every camera pose of DATASET.

    Reads the optical pass (camera model + poses) of DATASET and ACOUSTIC/occupancy.npz.
    Writes, per camera frame K, OUT/depth_K.png (16-bit, millimetres along the ray, or z
    with --z-depth; 0 = no surface) and OUT/depth_K_color.png (false colour, black = no
    surface), plus OUT/depth_stats.json (valid fraction and depth range per frame).
    """
    import numpy as np

    from sonar_mast3r.acoustic.render import DepthRenderer, check_max_range
    from sonar_mast3r.errors import ConfigError, DatasetError
    from sonar_mast3r.io.atomic import check_output_dir, staged_outputs, write_json
    from sonar_mast3r.io.grid import OccupancyGrid
    from sonar_mast3r.io.loader import detect_layout, load_dataset, reader_options

    try:
        max_range = check_max_range(max_range)  # before the dataset is read
    except ConfigError as exc:
        raise ConfigError(f"--max-range: {exc}") from None
    check_output_dir(out)
    grid = OccupancyGrid.load(acoustic_dir)
    kwargs = reader_options(detect_layout(dataset), sonar=False)  # the grid replaces the sonar
    ds = load_dataset(dataset, progress=True, **kwargs)
    if ds.optical is None or not ds.optical.frames:
        raise DatasetError(dataset, "the dataset has no optical pass (camera frames) to render")
    cam = ds.optical.camera
    if scale != 1.0:
        cam = cam.scaled(max(1, round(cam.width * scale)), max(1, round(cam.height * scale)))
    renderer = DepthRenderer(grid, cam, device=device or "cpu")  # the documented default
    records = []
    from rich.progress import track

    # all images and depth_stats.json replace an earlier run's together
    with staged_outputs(out) as stage:
        for frame in track(ds.optical.frames, description="rendering depth"):
            depth = renderer.render(
                frame.pose, subvoxel=subvoxel, z_depth=z_depth, max_range=max_range
            )
            d = depth.cpu().numpy()
            name = f"depth_{frame.index:04d}"
            write_depth_png(stage(f"{name}.png"), d)
            write_color_png(stage(f"{name}_color.png"), d)
            valid = np.isfinite(d)
            records.append(
                {
                    "index": frame.index,
                    "valid_fraction": float(valid.mean()),
                    "min_m": float(d[valid].min()) if valid.any() else None,
                    "median_m": float(np.median(d[valid])) if valid.any() else None,
                    "max_m": float(d[valid].max()) if valid.any() else None,
                }
            )
        stats = {
            "z_depth": z_depth,
            "subvoxel": subvoxel,
            "width": cam.width,
            "height": cam.height,
            "frames": records,
        }
        write_json(stage("depth_stats.json"), stats)
    typer.echo(f"rendered {len(records)} depth images ({cam.width}x{cam.height}) -> {out}")


def write_depth_png(path: Path, depth) -> None:
    """16-bit PNG of a depth image in millimetres (0 = no surface), written atomically."""
    import io

    import numpy as np
    from PIL import Image

    from sonar_mast3r.io.atomic import write_bytes

    mm = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).clip(0, 65535).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())


def depth_to_color(depth, vmin: float | None = None, vmax: float | None = None):
    """False-colour RGB uint8 (H, W, 3) of a depth image (turbo; black = no surface)."""
    import numpy as np
    from matplotlib import colormaps

    valid = np.isfinite(depth)
    if not valid.any():
        return np.zeros((*depth.shape, 3), dtype=np.uint8)
    lo = float(np.nanpercentile(depth, 1)) if vmin is None else vmin
    hi = float(np.nanpercentile(depth, 99)) if vmax is None else vmax
    t = np.clip((np.nan_to_num(depth, nan=lo) - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = (colormaps["turbo"](t)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def write_color_png(path: Path, depth) -> None:
    """False-colour PNG of a depth image, written atomically."""
    import io

    from PIL import Image

    from sonar_mast3r.io.atomic import write_bytes

    buf = io.BytesIO()
    Image.fromarray(depth_to_color(depth)).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())
