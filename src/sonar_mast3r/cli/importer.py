"""``sonar-mast3r import``: ROS bags and Oculus logs -> native dataset folder."""

from __future__ import annotations

import warnings
from pathlib import Path

import typer

from sonar_mast3r.errors import ConfigError, RecordingError


def register(app: typer.Typer) -> None:
    """Add the ``import`` command to ``app``."""
    app.command("import")(import_recording)


def import_recording(
    source: Path = typer.Argument(
        ...,
        help="ROS 1 .bag, ROS 2 .db3 / .mcap file or rosbag2 folder, or an Oculus .oculus log.",
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Native dataset folder to write (required unless --list)."
    ),
    list_topics: bool = typer.Option(
        False, "--list", help="Only list the recording's topics and what would be imported."
    ),
    sonar_topic: str | None = typer.Option(None, help="Sonar topic (default: auto-detect)."),
    camera_topic: str | None = typer.Option(None, help="Camera image topic (default: auto)."),
    camera_info_topic: str | None = typer.Option(
        None, help="CameraInfo topic (default: the camera topic's sibling camera_info)."
    ),
    base_frame: str | None = typer.Option(
        None, help="TF frame used as the world (default: root of the sensors' TF tree)."
    ),
    sonar_frame: str | None = typer.Option(None, help="Sonar TF frame (default: header)."),
    camera_frame: str | None = typer.Option(None, help="Camera TF frame (default: header)."),
    wrist_frame: str | None = typer.Option(
        None, help="TF frame of the wrist: store sensor-to-wrist extrinsics in the dataset."
    ),
    sonar_axes: str = typer.Option(
        "auto", help="Axes of the sonar TF frame: auto, projected, frd or flu."
    ),
    camera_axes: str = typer.Option(
        "optical", help="Axes of the camera TF frame: optical (x right, y down) or body."
    ),
    sonar_offset: float = typer.Option(0.0, help="Seconds added to sonar times (clock offset)."),
    camera_offset: float = typer.Option(0.0, help="Seconds added to camera times."),
    max_tf_gap: float = typer.Option(
        1.0,
        help="Longest TF dropout (or, for Oculus logs, gap between --trajectory poses) in s "
        "interpolated across; frames in longer gaps are skipped.",
    ),
    receive_time: bool = typer.Option(
        False, "--receive-time", help="Use the bag's receive times instead of header stamps."
    ),
    elevation_aperture: float | None = typer.Option(
        None,
        help="Sonar vertical aperture in degrees (default: from SonarImage messages, else 20).",
    ),
    sonar_image_order: str = typer.Option(
        "range_major", help="acoustic_msgs/SonarImage intensity order: range_major or beam_major."
    ),
    ignore_distortion: bool = typer.Option(
        False,
        "--ignore-distortion",
        help="Do not undistort plumb_bob images (drops the coefficients: geometry is then off).",
    ),
    no_sonar: bool = typer.Option(False, "--no-sonar", help="Do not import the sonar."),
    no_camera: bool = typer.Option(False, "--no-camera", help="Do not import the camera."),
    stride: int = typer.Option(1, min=1, help="Keep every N-th sensor message."),
    max_frames: int | None = typer.Option(None, min=1, help="Keep at most N frames per sensor."),
    trajectory: Path | None = typer.Option(
        None,
        help="Oculus logs: TUM file of sonar-to-world poses on the log's clock (plus "
        "--sonar-offset, as the pings).",
    ),
    identity_poses: bool = typer.Option(
        False, "--identity-poses", help="Oculus logs: no trajectory, write identity poses."
    ),
    jpg: bool = typer.Option(False, "--jpg", help="Store camera images as JPEG (lossy)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
) -> None:
    """Import a recording into a native dataset folder.

    Reads SOURCE: a ROS 1 bag, a ROS 2 bag (SQLite .db3 or MCAP .mcap, file or folder) with
    sonar (marine_acoustic_msgs/ProjectedSonarImage, acoustic_msgs/SonarImage or Oculus pings
    in apl_msgs/RawData), camera (sensor_msgs/Image or CompressedImage + CameraInfo) and TF
    topics; or a Blueprint .oculus log (v1 binary or v2 SQLite) with a --trajectory. Sensor
    poses are composed from TF and interpolated to each frame's time; frames without a
    trustworthy pose are skipped and counted. Writes the native dataset at --out (meta.json,
    acoustic/, optical/) and prints what was imported, skipped and where the streams have gaps.
    """
    from rich.console import Console
    from rich.markup import escape

    console = Console(stderr=True)
    suffix = source.suffix.lower()
    if list_topics:
        _list(source, console)
        return
    if out is None:
        raise RecordingError("--out DATASET is required (or use --list to inspect SOURCE)")
    from sonar_mast3r.io.native import check_target, write_native

    check_target(out, overwrite)  # fail before a long read, not after it
    from sonar_mast3r.io.sync import SyncConfig

    oculus = suffix == ".oculus"
    given = {  # option -> whether it was set; each applies to one kind of source only
        "--sonar-topic": sonar_topic is not None,
        "--camera-topic": camera_topic is not None,
        "--camera-info-topic": camera_info_topic is not None,
        "--base-frame": base_frame is not None,
        "--sonar-frame": sonar_frame is not None,
        "--camera-frame": camera_frame is not None,
        "--wrist-frame": wrist_frame is not None,
        "--sonar-axes": sonar_axes != "auto",
        "--camera-axes": camera_axes != "optical",
        "--camera-offset": camera_offset != 0.0,
        "--receive-time": receive_time,
        "--sonar-image-order": sonar_image_order != "range_major",
        "--ignore-distortion": ignore_distortion,
        "--no-sonar": no_sonar,
        "--no-camera": no_camera,
    }
    ros_only = [k for k, v in given.items() if v]
    oculus_only = [
        k for k, v in (("--trajectory", trajectory), ("--identity-poses", identity_poses)) if v
    ]
    if oculus and ros_only:
        raise ConfigError(
            f"{', '.join(ros_only)}: ROS options; an Oculus log ({source.name}) has a sonar only, "
            "timed on its own clock (--sonar-offset, --trajectory apply)"
        )
    if not oculus and oculus_only:
        raise ConfigError(
            f"{', '.join(oculus_only)}: options for Oculus .oculus logs; a ROS recording takes "
            "its poses from TF"
        )
    if trajectory is not None and identity_poses:
        raise ConfigError("give --trajectory or --identity-poses, not both")
    if elevation_aperture is not None and not 0.0 < elevation_aperture < 180.0:
        raise ConfigError(
            f"--elevation-aperture must be in (0, 180) degrees, got {elevation_aperture}"
        )
    try:
        sync = SyncConfig(
            sonar_offset=sonar_offset, camera_offset=camera_offset, max_tf_gap=max_tf_gap
        )
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise ConfigError(f"invalid import option: {exc}") from None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if oculus:
            import math

            from sonar_mast3r.io.oculus import read_oculus

            dataset = read_oculus(
                source,
                trajectory=trajectory,
                identity_poses=identity_poses,
                time_offset=sonar_offset,
                max_gap=max_tf_gap,
                elevation_aperture=math.radians(
                    20.0 if elevation_aperture is None else elevation_aperture
                ),
                max_frames=max_frames,
                stride=stride,
            )
        else:
            from sonar_mast3r.io.ros import RosImportConfig, read_recording

            try:
                cfg = RosImportConfig(
                    sonar_topic=sonar_topic,
                    camera_topic=camera_topic,
                    camera_info_topic=camera_info_topic,
                    base_frame=base_frame,
                    sonar_frame=sonar_frame,
                    camera_frame=camera_frame,
                    wrist_frame=wrist_frame,
                    sonar_axes=sonar_axes,
                    camera_axes=camera_axes,
                    sonar_image_order=sonar_image_order,
                    distortion="ignore" if ignore_distortion else "undistort",
                    use_header_stamp=not receive_time,
                    elevation_aperture_deg=elevation_aperture,
                    sync=sync,
                    skip_sonar=no_sonar,
                    skip_camera=no_camera,
                    stride=stride,
                    max_frames=max_frames,
                )
            except ValueError as exc:
                raise ConfigError(f"invalid import option: {exc}") from None
            dataset = read_recording(source, cfg, progress=True)
    for w in caught:
        console.print(f"[yellow]warning:[/] {escape(str(w.message))}", highlight=False)
    write_native(
        dataset, out, overwrite=overwrite, image_format="jpg" if jpg else "png", progress=True
    )
    _summary(dataset, out, console)


def _list(source: Path, console) -> None:
    from rich.markup import escape
    from rich.table import Table

    if source.suffix.lower() == ".oculus":
        from sonar_mast3r.io.oculus import read_oculus_log

        log = read_oculus_log(source)
        p = log.pings[0]
        console.print(
            f"{source}: Oculus log v{log.version}, {len(log.pings)} ping(s), "
            f"{p.n_beams} beams x {p.n_ranges} ranges, {p.range_resolution * p.n_ranges:.2f} m, "
            f"t = [{log.times.min():.3f}, {log.times.max():.3f}]",
            highlight=False,
            markup=False,
        )
        return
    from sonar_mast3r.io.ros import RosImportConfig, inspect_recording
    from sonar_mast3r.io.ros.reader import pick_topics

    info = inspect_recording(source)
    table = Table(title=escape(f"{source} ({info.storage}, ROS {info.ros_version})"))
    for col in ("topic", "type", "messages"):
        table.add_column(col)
    for t in info.topics:
        table.add_row(escape(t.topic), escape(t.msgtype), str(t.count))
    console.print(table)
    console.print(
        f"time span: {info.start:.3f} .. {info.end:.3f} s ({info.end - info.start:.1f} s)"
    )
    try:
        sonar, cam, cinfo = pick_topics(info, RosImportConfig())
        console.print(
            f"auto-detected: sonar {sonar}, camera {cam}, camera info {cinfo}", markup=False
        )
    except RecordingError as exc:
        console.print(f"auto-detection: {exc}", highlight=False, markup=False)


def _summary(dataset, out: Path, console) -> None:
    rep = dataset.metadata.get("import", {})
    lines = [f"wrote {out}"]
    if dataset.acoustic is not None:
        g = dataset.acoustic.geometry
        lines.append(
            f"  sonar : {len(dataset.acoustic.frames)} frame(s), {g.n_beams} beams x "
            f"{g.n_ranges} ranges, max range {g.max_range:.2f} m"
        )
    if dataset.optical is not None:
        c = dataset.optical.camera
        lines.append(
            f"  camera: {len(dataset.optical.frames)} frame(s), {c.model} {c.width}x{c.height}"
        )
    for key in ("sonar", "camera"):
        r = rep.get(key)
        if isinstance(r, dict):
            skipped = {
                k: r[k]
                for k in ("outside_tf", "non_monotonic", "corrupt", "geometry_changed")
                if r.get(k)
            }
            if skipped:
                lines.append(f"  {key} skipped: {skipped}")
            if r.get("gaps"):
                gaps = ", ".join(f"[{a:.3f}, {b:.3f}]" for a, b in r["gaps"][:5])
                more = f" (+{len(r['gaps']) - 5} more)" if len(r["gaps"]) > 5 else ""
                lines.append(f"  {key} gaps: {gaps}{more}")
    if rep.get("gaps"):
        lines.append(f"  gaps: {len(rep['gaps'])}")
    console.print("\n".join(lines), highlight=False, markup=False)
