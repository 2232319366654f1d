"""Read a ROS 1 ``.bag`` or ROS 2 (SQLite ``.db3`` / MCAP ``.mcap``) recording into a Dataset.

Pipeline (:func:`read_recording`):

1. open the recording with ``rosbags`` (``AnyReader``); types the bag does not define come
   from :func:`~sonar_mast3r.io.ros.msgdefs.build_typestore`;
2. pick the topics: the options, or auto-detection by message type (one sonar topic of
   ``ProjectedSonarImage`` / ``SonarImage`` / ``apl_msgs/RawData``, one camera topic of
   ``Image`` / ``CompressedImage`` with its ``CameraInfo``, and ``/tf`` + ``/tf_static``);
3. decode every message in time order, collecting TF samples into a
   :class:`~sonar_mast3r.io.sync.TransformBuffer`;
4. put each sensor time on the TF clock (``+ offset``), drop non-monotonic samples, and look
   up ``T_base_sensor`` (SLERP / linear interpolation, never extrapolation); frames outside
   the TF span (or in a TF dropout) are skipped and counted;
5. convert message frames to the package's sonar / OpenCV camera axes.

What was skipped, and why, is in ``dataset.metadata["import"]`` and in one warning per stream.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.camera import CameraFrame
from sonar_mast3r.io.dataset import AcousticPass, Calibration, Dataset, OpticalPass
from sonar_mast3r.io.oculus import parse_ping, ping_geometry, same_geometry
from sonar_mast3r.io.poses import validate_pose
from sonar_mast3r.io.ros import messages as msgs
from sonar_mast3r.io.ros import msgdefs as defs
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry
from sonar_mast3r.io.sync import SyncConfig, TransformBuffer, find_gaps, monotonic_mask

ROS_SUFFIXES = (".bag", ".db3", ".mcap")


class RosImportConfig(BaseModel):
    """Options of a ROS recording import; ``None`` means auto-detect."""

    model_config = ConfigDict(extra="forbid")

    sonar_topic: str | None = None
    camera_topic: str | None = None
    camera_info_topic: str | None = None
    base_frame: str | None = None
    """World frame of the poses; default: the root of the TF tree holding the sensors."""
    sonar_frame: str | None = None
    """TF frame of the sonar; default: the messages' ``header.frame_id``."""
    camera_frame: str | None = None
    """TF frame of the camera; default: the images' ``header.frame_id``."""
    wrist_frame: str | None = None
    """If set, ``calibration`` gets sensor-to-wrist extrinsics from TF."""
    sonar_axes: Literal["auto", "projected", "frd", "flu"] = "auto"
    """Axes of the sonar TF frame (see :mod:`~sonar_mast3r.io.ros.messages`); ``auto``:
    ``projected`` for ProjectedSonarImage, ``frd`` for SonarImage and Oculus pings."""
    camera_axes: Literal["optical", "body"] = "optical"
    """``optical``: the camera TF frame is x right, y down, z forward (REP-103 ``*_optical``);
    ``body``: x forward, y left, z up (a ``camera_link``)."""
    sonar_image_order: Literal["range_major", "beam_major"] = "range_major"
    distortion: Literal["undistort", "ignore"] = "undistort"
    use_header_stamp: bool = True
    """Sensor time from ``header.stamp`` (else the bag's receive time)."""
    elevation_aperture_deg: float = Field(20.0, gt=0, lt=180)
    """The sonar's vertical aperture; messages do not carry it (Oculus M3000d: 20 deg)."""
    sync: SyncConfig = Field(default_factory=SyncConfig)
    skip_sonar: bool = False
    skip_camera: bool = False
    max_frames: int | None = Field(None, gt=0)
    """Keep at most this many frames per sensor (after ``stride``)."""
    stride: int = Field(1, ge=1)
    """Keep every ``stride``-th message of each sensor topic."""


@dataclass
class TopicInfo:
    topic: str
    msgtype: str
    count: int


@dataclass
class RecordingInfo:
    """Topics of a recording and what auto-detection would pick."""

    path: Path
    ros_version: int
    storage: str
    topics: list[TopicInfo]
    start: float
    end: float

    def of_types(self, types: tuple[str, ...]) -> list[TopicInfo]:
        return [t for t in self.topics if t.msgtype in types]


@dataclass
class StreamReport:
    """What happened to one sensor stream during import."""

    topic: str
    messages: int = 0
    kept: int = 0
    corrupt: int = 0
    """Messages that failed to deserialise or decode."""
    non_monotonic: int = 0
    outside_tf: int = 0
    """Frames whose time lies outside the TF samples (or in a TF gap): no trustworthy pose."""
    geometry_changed: int = 0
    other: int = 0
    """Messages that are valid but not sensor frames (e.g. Oculus fire echoes in RawData)."""
    stride_skipped: int = 0
    zero_stamp: int = 0
    """Messages with an unset header stamp (receive time used instead)."""
    gaps: list[tuple[float, float]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def note(self, text: str) -> None:
        if len(self.problems) < 10:
            self.problems.append(text)

    @property
    def skipped(self) -> int:
        return self.corrupt + self.non_monotonic + self.outside_tf + self.geometry_changed

    def as_dict(self) -> dict[str, Any]:
        return {
            "topic": self.topic,
            "messages": self.messages,
            "kept": self.kept,
            "corrupt": self.corrupt,
            "non_monotonic": self.non_monotonic,
            "outside_tf": self.outside_tf,
            "geometry_changed": self.geometry_changed,
            "other": self.other,
            "stride_skipped": self.stride_skipped,
            "zero_stamp": self.zero_stamp,
            "gaps": [list(g) for g in self.gaps],
            "problems": list(self.problems),
        }


def is_ros_recording(path: str | Path) -> bool:
    """True for a ``.bag`` / ``.db3`` / ``.mcap`` file or a rosbag2 folder (``metadata.yaml``)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in ROS_SUFFIXES


def _open_reader(path: Path):
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    if not is_ros_recording(path):
        raise RecordingError(
            f"{path}: not a ROS recording (expected a .bag, .db3 or .mcap file or a rosbag2 folder)"
        )
    target = path
    if (
        path.is_file()
        and path.suffix in (".db3", ".mcap")
        and (path.parent / "metadata.yaml").is_file()
    ):
        target = path.parent  # the folder knows about split files and compression
    ros_version = 1 if target.suffix == ".bag" else 2
    store = defs.build_typestore(ros_version)
    try:
        reader = AnyReader([target], default_typestore=store)
        reader.open()
    except Exception as exc:  # rosbags raises many kinds; all mean "cannot read this file"
        raise RecordingError(
            f"{path}: cannot open the recording ({type(exc).__name__}: {exc}). A truncated "
            "ROS 1 bag can be repaired with `rosbag reindex`; a ROS 2 bag with `ros2 bag reindex`."
        ) from None
    # bags may define only some of their types (or none): add ours for the ones they lack
    missing = {
        c.msgtype
        for c in reader.connections
        if c.msgtype not in reader.typestore.fielddefs and c.msgtype in store.fielddefs
    }
    if missing:
        needed: dict = {}
        for name in sorted(missing):
            _collect_types(store, name, needed, reader.typestore.fielddefs)
        reader.typestore.register(needed)
    return reader, ros_version, store


def _collect_types(store, name: str, out: dict, have) -> None:
    if name in out or name in have or name not in store.fielddefs:
        return
    out[name] = store.fielddefs[name]
    _consts, fields = store.fielddefs[name]
    for _fname, desc in fields:
        for sub in _type_names(desc):
            _collect_types(store, sub, out, have)


def _type_names(desc) -> list[str]:
    kind, arg = desc
    if getattr(kind, "name", "") == "NAME":
        return [arg]
    if isinstance(arg, tuple) and arg and isinstance(arg[0], tuple):
        return _type_names(arg[0])
    return []


def inspect_recording(path: str | Path) -> RecordingInfo:
    """Topics, types and message counts of a recording (no message is decoded)."""
    path = Path(path)
    reader, ros_version, _ = _open_reader(path)
    try:
        topics = [
            TopicInfo(name, info.msgtype or "?", int(info.msgcount))
            for name, info in sorted(reader.topics.items())
        ]
        storage = "rosbag1" if ros_version == 1 else _storage_name(path)
        start = reader.start_time * 1e-9 if reader.message_count else 0.0
        end = reader.end_time * 1e-9 if reader.message_count else 0.0
        return RecordingInfo(path, ros_version, storage, topics, start, end)
    finally:
        reader.close()


def _storage_name(path: Path) -> str:
    if path.is_dir():
        files = {p.suffix for p in path.iterdir()}
        return "mcap" if ".mcap" in files else "sqlite3"
    return "mcap" if path.suffix == ".mcap" else "sqlite3"


def _pick_topics(
    info: RecordingInfo, cfg: RosImportConfig
) -> tuple[str | None, str | None, str | None]:
    by_name = {t.topic: t for t in info.topics}

    def check(topic: str | None, types: tuple[str, ...], what: str) -> None:
        if topic is None:
            return
        if topic not in by_name:
            raise RecordingError(
                f"{info.path}: no topic {topic!r} for the {what} "
                f"(topics: {', '.join(sorted(by_name)) or 'none'})"
            )
        if by_name[topic].msgtype not in types:
            raise RecordingError(
                f"{info.path}: topic {topic!r} has type {by_name[topic].msgtype}, not a {what} "
                f"type ({', '.join(types)})"
            )

    sonar = cam = cinfo = None
    if not cfg.skip_sonar:
        sonar = cfg.sonar_topic
        check(sonar, defs.SONAR_TYPES, "sonar")
        if sonar is None:
            cands = [t for t in info.of_types(defs.SONAR_TYPES) if t.count > 0]
            # a driver may publish both decoded images and raw pings: prefer decoded ones
            for types in ((defs.PROJECTED_SONAR_IMAGE,), (defs.SONAR_IMAGE,), (defs.RAW_DATA,)):
                sel = [t for t in cands if t.msgtype in types]
                if len(sel) > 1:
                    raise RecordingError(
                        f"{info.path}: several sonar topics ({', '.join(t.topic for t in sel)}); "
                        "choose one with --sonar-topic"
                    )
                if sel:
                    sonar = sel[0].topic
                    break
    if not cfg.skip_camera:
        cam = cfg.camera_topic
        check(cam, defs.IMAGE_TYPES, "camera")
        infos = [t.topic for t in info.of_types((defs.CAMERA_INFO,))]
        if cam is None:
            cands = [t for t in info.of_types(defs.IMAGE_TYPES) if t.count > 0]
            # an image topic with a CameraInfo beside it is a camera; others may be sonar views
            paired = [t for t in cands if _sibling_info(t.topic, infos)]
            sel = paired or cands
            raw = [t for t in sel if t.msgtype == defs.IMAGE]
            if len(sel) > 1 and len(raw) == 1:
                sel = raw  # prefer the raw image over its compressed republication
            if len(sel) > 1:
                raise RecordingError(
                    f"{info.path}: several camera image topics "
                    f"({', '.join(t.topic for t in sel)}); "
                    "choose one with --camera-topic"
                )
            cam = sel[0].topic if sel else None
        if cam is not None:
            cinfo = cfg.camera_info_topic
            check(cinfo, (defs.CAMERA_INFO,), "camera info")
            if cinfo is None:
                cinfo = _sibling_info(cam, infos) or (infos[0] if len(infos) == 1 else None)
            if cinfo is None:
                raise RecordingError(
                    f"{info.path}: no sensor_msgs/CameraInfo for camera topic {cam!r}; give "
                    "--camera-info-topic, or --no-camera to import the sonar only"
                )
    if sonar is None and cam is None:
        raise RecordingError(
            f"{info.path}: no sonar or camera topic found (types: "
            f"{', '.join(sorted({t.msgtype for t in info.topics})) or 'none'})"
        )
    return sonar, cam, cinfo


def _sibling_info(topic: str, infos: list[str]) -> str | None:
    parts = topic.rstrip("/").split("/")
    for k in range(len(parts) - 1, 0, -1):
        cand = "/".join(parts[:k]) + "/camera_info"
        if cand in infos:
            return cand
    return None


@dataclass(eq=False)
class _Sample:
    stamp: float
    frame_id: str
    payload: Any


def read_recording(
    path: str | Path,
    config: RosImportConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    **overrides: Any,
) -> Dataset:
    """Import a ROS recording as a :class:`~sonar_mast3r.io.dataset.Dataset`.

    Args:
        path: ``.bag`` (ROS 1), ``.db3`` / ``.mcap`` file or rosbag2 folder (ROS 2).
        config: options (:class:`RosImportConfig`); keyword ``overrides`` replace its fields.
        progress: called as ``progress(done, total)`` while messages are read.

    Sonar poses are ``T_base_sonar`` in the package's sonar axes, camera poses
    ``T_base_camera`` in OpenCV axes, both interpolated to each frame's time. Raises
    :class:`RecordingError` for unreadable recordings, missing topics / TF frames, or when no
    frame of a selected stream has a pose.
    """
    path = Path(path)
    cfg = config or RosImportConfig()
    if overrides:
        cfg = RosImportConfig.model_validate({**cfg.model_dump(), **overrides})
    reader, ros_version, _ = _open_reader(path)
    try:
        info = RecordingInfo(
            path,
            ros_version,
            "rosbag1" if ros_version == 1 else _storage_name(path),
            [
                TopicInfo(n, i.msgtype or "?", int(i.msgcount))
                for n, i in sorted(reader.topics.items())
            ],
            0.0,
            0.0,
        )
        sonar_topic, cam_topic, info_topic = _pick_topics(info, cfg)
        types = {t.topic: t.msgtype for t in info.topics}
        tf_topics = [t.topic for t in info.topics if t.msgtype == defs.TF_MESSAGE]
        wanted = {sonar_topic, cam_topic, info_topic, *tf_topics} - {None}
        conns = [c for c in reader.connections if c.topic in wanted]
        total = sum(c.msgcount for c in conns)
        tf = TransformBuffer(max_gap=cfg.sync.max_tf_gap, tolerance=cfg.sync.tolerance)
        sonar_rep = StreamReport(sonar_topic or "")
        cam_rep = StreamReport(cam_topic or "")
        sonar_samples: list[_Sample] = []
        cam_samples: list[_Sample] = []
        camera_infos: list[Any] = []
        tf_corrupt = 0
        truncated = None
        done = 0
        it = reader.messages(connections=conns)
        while True:
            try:
                conn, t_ns, raw = next(it)
            except StopIteration:
                break
            except Exception as exc:  # a corrupt chunk ends the readable part of the file
                truncated = f"{type(exc).__name__}: {exc}"
                break
            done += 1
            if progress is not None and (done % 64 == 0 or done == total):
                progress(done, total)
            topic = conn.topic
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                if topic == sonar_topic:
                    sonar_rep.messages += 1
                    sonar_rep.corrupt += 1
                    sonar_rep.note(f"undecodable message at {t_ns * 1e-9:.6f}: {exc}")
                elif topic == cam_topic:
                    cam_rep.messages += 1
                    cam_rep.corrupt += 1
                    cam_rep.note(f"undecodable message at {t_ns * 1e-9:.6f}: {exc}")
                else:
                    tf_corrupt += 1
                continue
            if topic in tf_topics:
                static = topic.rstrip("/").endswith("tf_static")
                for tr in msg.transforms:
                    r, q = tr.transform.translation, tr.transform.rotation
                    tf.add(
                        tr.header.frame_id,
                        tr.child_frame_id,
                        msgs.stamp_seconds(tr.header.stamp),
                        (r.x, r.y, r.z),
                        (q.x, q.y, q.z, q.w),
                        static=static,
                    )
            elif topic == info_topic:
                camera_infos.append(msg)
            elif topic == sonar_topic:
                _collect(msg, t_ns, sonar_rep, sonar_samples, cfg, types[topic], path)
            elif topic == cam_topic:
                _collect(msg, t_ns, cam_rep, cam_samples, cfg, types[topic], path)
        if progress is not None:
            progress(total, total)
    finally:
        reader.close()

    report: dict[str, Any] = {
        "source": str(path),
        "format": info.storage,
        "ros_version": ros_version,
        "tf_messages": tf.stats.messages,
        "tf_corrupt": tf_corrupt,
        "tf_duplicates": 0,
        "tf_out_of_order": 0,
        "truncated": truncated,
        "sync": cfg.sync.model_dump(),
    }
    if truncated:
        warnings.warn(
            f"{path}: the recording is damaged after {done} of {total} messages ({truncated}); "
            "imported what came before",
            stacklevel=2,
        )
    if not tf_topics or tf.stats.messages == 0:
        raise RecordingError(
            f"{path}: the recording has no TF (tf2_msgs/TFMessage on /tf or /tf_static); sensor "
            "poses cannot be computed"
        )
    tf.finalize()
    report["tf_duplicates"] = tf.stats.duplicates
    report["tf_out_of_order"] = tf.stats.out_of_order
    report["tf_reparented"] = list(tf.stats.reparented)

    acoustic = optical = None
    calib = Calibration()
    frames_used: dict[str, str] = {}
    base = cfg.base_frame
    if sonar_topic is not None:
        acoustic, s_frame, base = _build_acoustic(
            sonar_samples, sonar_rep, tf, cfg, types[sonar_topic], base, path
        )
        frames_used["sonar"] = s_frame
        report["sonar"] = sonar_rep.as_dict()
    if cam_topic is not None:
        optical, c_frame, base = _build_optical(
            cam_samples, cam_rep, camera_infos, tf, cfg, base, path, report
        )
        frames_used["camera"] = c_frame
        report["camera"] = cam_rep.as_dict()
    report["base_frame"] = base
    report["frames"] = frames_used
    if cfg.wrist_frame is not None:
        calib = _calibration(tf, cfg, frames_used, acoustic, optical, types.get(sonar_topic or ""))
    for rep, what in ((sonar_rep, "sonar"), (cam_rep, "camera")):
        if rep.topic and rep.skipped:
            warnings.warn(
                f"{path}: {what} topic {rep.topic}: skipped {rep.skipped} of {rep.messages} "
                f"frame(s) ({rep.outside_tf} outside the TF time span, {rep.non_monotonic} "
                f"non-monotonic, {rep.corrupt} corrupt, {rep.geometry_changed} with another "
                f"geometry); kept {rep.kept}",
                stacklevel=2,
            )
    return Dataset(
        root=path,
        name=path.stem if path.is_file() else path.name,
        acoustic=acoustic,
        optical=optical,
        calibration=calib,
        metadata={
            "source": str(path),
            "format": info.storage,
            "sonar_topic": sonar_topic,
            "camera_topic": cam_topic,
            "import": report,
        },
    )


def _collect(msg, t_ns: int, rep: StreamReport, out: list[_Sample], cfg, msgtype, path) -> None:
    rep.messages += 1
    if (rep.messages - 1) % cfg.stride:
        rep.stride_skipped += 1
        return
    if cfg.max_frames is not None and len(out) >= cfg.max_frames:
        rep.stride_skipped += 1
        return
    stamp = t_ns * 1e-9
    if cfg.use_header_stamp:
        hs = msg.header.stamp
        if hs.sec == 0 and hs.nanosec == 0:
            rep.zero_stamp += 1
        else:
            stamp = msgs.stamp_seconds(hs)
    where = f"{path} {rep.topic} @ {stamp:.6f}"
    try:
        if msgtype == defs.PROJECTED_SONAR_IMAGE:
            payload: Any = msgs.decode_projected_sonar_image(msg, where)
        elif msgtype == defs.SONAR_IMAGE:
            payload = msgs.decode_sonar_image(msg, where, cfg.sonar_image_order)
        elif msgtype == defs.RAW_DATA:
            data = bytes(np.asarray(msg.data, dtype=np.uint8))
            from sonar_mast3r.io.oculus import is_ping_message

            if not is_ping_message(data):
                rep.other += 1
                rep.messages -= 1
                return
            payload = parse_ping(data, where)
        elif msgtype == defs.IMAGE:
            payload = msgs.decode_image(msg, where)
        elif msgtype == defs.COMPRESSED_IMAGE:
            payload = msgs.decode_compressed_image(msg, where)
        else:  # pragma: no cover - topics are filtered by type before
            raise RecordingError(f"{where}: unexpected type {msgtype}")
    except RecordingError as exc:
        rep.corrupt += 1
        rep.note(str(exc))
        return
    out.append(_Sample(stamp, msg.header.frame_id.lstrip("/"), payload))


def _ordered(
    samples: list[_Sample], rep: StreamReport, offset: float
) -> tuple[list[_Sample], np.ndarray]:
    t = np.array([s.stamp for s in samples], dtype=np.float64) + offset
    keep = monotonic_mask(t)
    rep.non_monotonic += int(keep.size - keep.sum())
    kept = [s for s, k in zip(samples, keep, strict=True) if k]
    return kept, t[keep]


def _resolve_base(tf: TransformBuffer, frame: str, base: str | None, path: Path) -> str:
    if frame not in tf.frames:
        known = ", ".join(sorted(tf.frames))
        raise RecordingError(
            f"{path}: sensor frame {frame!r} is not in TF (frames: {known}); set the frame "
            "option or publish its transform"
        )
    return base if base is not None else tf.root_of(frame)


def _poses(
    tf: TransformBuffer, base: str, frame: str, times: np.ndarray, T_fix: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    T, valid = tf.lookup(base, frame, times)
    return T @ T_fix, valid


def _sonar_axes(cfg: RosImportConfig, msgtype: str) -> str:
    if cfg.sonar_axes != "auto":
        return cfg.sonar_axes
    return "projected" if msgtype == defs.PROJECTED_SONAR_IMAGE else "frd"


def _build_acoustic(samples, rep: StreamReport, tf, cfg, msgtype, base, path):
    kept, t = _ordered(samples, rep, cfg.sync.sonar_offset)
    if not kept:
        raise RecordingError(f"{path}: no decodable sonar frame on {rep.topic} ({_why(rep)})")
    frame = (cfg.sonar_frame or kept[0].frame_id).lstrip("/")
    base = _resolve_base(tf, frame, base, path)
    T_fix = msgs.axes_transform(_sonar_axes(cfg, msgtype))
    T, valid = _poses(tf, base, frame, t, T_fix)
    rep.outside_tf += int((~valid).sum())
    ap = math.radians(cfg.elevation_aperture_deg)
    geometry: SonarGeometry | None = None
    frames: list[SonarFrame] = []
    for s, ts, Ti, ok in zip(kept, t, T, valid, strict=True):
        if not ok:
            continue
        if msgtype == defs.RAW_DATA:
            g = ping_geometry(s.payload, ap)
            img = s.payload.image
            img = img if img.dtype == np.uint8 else img.astype(np.float32)
        else:
            g = msgs.scan_geometry(s.payload, ap, msgtype.split("/")[-1])
            img = s.payload.image
        if geometry is None:
            geometry = g
        elif not same_geometry(geometry, g):
            rep.geometry_changed += 1
            continue
        pose = validate_pose(Ti, path, f"sonar pose at t={ts:.6f}")
        frames.append(SonarFrame(image=img, timestamp=float(ts), pose=pose, index=len(frames)))
    if not frames:
        span = tf.time_span(frame, base)
        raise RecordingError(
            f"{path}: none of the {len(kept)} sonar frame(s) on {rep.topic} has a pose: their "
            f"times [{t[0]:.3f}, {t[-1]:.3f}] s lie outside the TF span {_fmt_span(span)} of "
            f"{base} -> {frame} (check --sonar-offset, or the TF recording)"
        )
    rep.kept = len(frames)
    rep.gaps = [(g.start, g.end) for g in find_gaps(t, rep.topic, cfg.sync.gap_factor)]
    assert geometry is not None
    return AcousticPass(geometry=geometry, frames=frames), frame, base


def _build_optical(samples, rep, infos, tf, cfg, base, path, report):
    kept, t = _ordered(samples, rep, cfg.sync.camera_offset)
    if not kept:
        raise RecordingError(f"{path}: no decodable camera frame on {rep.topic} ({_why(rep)})")
    if not infos:
        raise RecordingError(f"{path}: the camera info topic holds no message")
    calib = msgs.camera_from_info(infos[0], f"{path} camera info", cfg.distortion)
    k0 = msgs.camera_matrix(infos[0])
    changed = sum(1 for m in infos[1:] if not np.array_equal(msgs.camera_matrix(m), k0))
    if changed:
        rep.note(f"{changed} CameraInfo message(s) differ from the first; the first is used")
    report["camera_model"] = {
        "distortion_model": calib.distortion_model,
        "distortion": calib.distortion.tolist(),
        "undistorted": calib.maps is not None,
    }
    frame = (cfg.camera_frame or kept[0].frame_id).lstrip("/")
    base = _resolve_base(tf, frame, base, path)
    T_fix = np.eye(4)
    if cfg.camera_axes == "body":
        T_fix[:3, :3] = msgs.BODY_FROM_OPTICAL
    T, valid = _poses(tf, base, frame, t, T_fix)
    rep.outside_tf += int((~valid).sum())
    cam = calib.camera
    frames: list[CameraFrame] = []
    for s, ts, Ti, ok in zip(kept, t, T, valid, strict=True):
        if not ok:
            continue
        img = s.payload
        if img.shape[:2] != (cam.height, cam.width):
            rep.geometry_changed += 1
            rep.note(
                f"image {img.shape[1]}x{img.shape[0]} at {ts:.6f} does not match CameraInfo "
                f"{cam.width}x{cam.height}"
            )
            continue
        pose = validate_pose(Ti, path, f"camera pose at t={ts:.6f}")
        frames.append(CameraFrame(calib.apply(img), float(ts), pose, index=len(frames)))
    if not frames:
        span = tf.time_span(frame, base)
        raise RecordingError(
            f"{path}: none of the {len(kept)} camera frame(s) on {rep.topic} has a pose "
            f"({_why(rep)}; TF span {_fmt_span(span)} of {base} -> {frame})"
        )
    rep.kept = len(frames)
    rep.gaps = [(g.start, g.end) for g in find_gaps(t, rep.topic, cfg.sync.gap_factor)]
    return OpticalPass(camera=cam, frames=frames), frame, base


def _calibration(tf, cfg, frames_used, acoustic, optical, sonar_type) -> Calibration:
    cal = Calibration()
    wrist = cfg.wrist_frame.lstrip("/")
    if acoustic is not None:
        t = np.array([acoustic.frames[0].timestamp])
        T, ok = tf.lookup(wrist, frames_used["sonar"], t)
        if ok[0]:
            cal.T_wrist_sonar = T[0] @ msgs.axes_transform(_sonar_axes(cfg, sonar_type or ""))
    if optical is not None:
        t = np.array([optical.frames[0].timestamp])
        T, ok = tf.lookup(wrist, frames_used["camera"], t)
        if ok[0]:
            fix = np.eye(4)
            if cfg.camera_axes == "body":
                fix[:3, :3] = msgs.BODY_FROM_OPTICAL
            cal.T_wrist_camera = T[0] @ fix
    return cal


def _why(rep: StreamReport) -> str:
    parts = [f"{rep.messages} message(s)", f"{rep.corrupt} corrupt"]
    if rep.problems:
        parts.append(f"first problem: {rep.problems[0]}")
    return ", ".join(parts)


def _fmt_span(span: tuple[float, float] | None) -> str:
    if span is None:
        return "(none)"
    a, b = span
    if not math.isfinite(a):
        return "(static: all times)"
    return f"[{a:.3f}, {b:.3f}] s"
