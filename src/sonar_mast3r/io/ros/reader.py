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

import contextlib
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonar_mast3r.errors import ConfigError, RecordingError
from sonar_mast3r.io.camera import CameraFrame
from sonar_mast3r.io.dataset import AcousticPass, Calibration, Dataset, OpticalPass
from sonar_mast3r.io.oculus import (
    MAX_MESSAGE_BYTES,
    OCULUS_ID,
    is_ping_message,
    parse_ping,
    ping_geometry,
    same_geometry,
)
from sonar_mast3r.io.poses import validate_pose
from sonar_mast3r.io.ros import messages as msgs
from sonar_mast3r.io.ros import msgdefs as defs
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry
from sonar_mast3r.io.sync import SyncConfig, TransformBuffer, find_gaps

ROS_SUFFIXES = (".bag", ".db3", ".mcap")
DEFAULT_ELEVATION_DEG = 20.0  # Oculus M3000d vertical aperture
_OCULUS_MAGIC = OCULUS_ID.to_bytes(2, "little")  # every Oculus message starts with it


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
    elevation_aperture_deg: float | None = Field(None, gt=0, lt=180)
    """The sonar's vertical aperture; ``None``: ``SonarImage.elevation_beamwidth`` when the
    messages state it, else 20 deg (Oculus M3000d). Other messages do not carry it."""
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


def pick_topics(
    info: RecordingInfo, cfg: RosImportConfig
) -> tuple[str | None, str | None, str | None]:
    """``(sonar topic, camera topic, camera info topic)`` from the options or by type."""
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
            if sel and not infos and sonar is not None:
                # images but no calibration at all (e.g. a rendered sonar view): sonar only
                warnings.warn(
                    f"{info.path}: image topic(s) {', '.join(t.topic for t in sel)} have no "
                    "sensor_msgs/CameraInfo; importing the sonar only (give --camera-topic and "
                    "--camera-info-topic to import a camera)",
                    stacklevel=3,
                )
                sel = []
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


@contextlib.contextmanager
def _progress_bar(label: str):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        transient=True,
    ) as bar:
        task = bar.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


def _iterate(reader, conns, progress, state: dict):
    """Messages of ``conns`` in time order; a damaged tail ends the iteration (noted)."""
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, t_ns, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # a corrupt chunk ends the readable part of the file
            state["truncated"] = f"{type(exc).__name__}: {exc}"
            return
        state["done"] += 1
        if progress is not None and (state["done"] % 64 == 0):
            progress(state["done"], state["total"])
        yield conn, t_ns, raw


def read_recording(
    path: str | Path,
    config: RosImportConfig | None = None,
    *,
    progress: bool | Callable[[int, int], None] | None = None,
    **overrides: Any,
) -> Dataset:
    """Import a ROS recording as a :class:`~sonar_mast3r.io.dataset.Dataset`.

    Args:
        path: ``.bag`` (ROS 1), ``.db3`` / ``.mcap`` file or rosbag2 folder (ROS 2).
        config: options (:class:`RosImportConfig`); keyword ``overrides`` replace its fields.
        progress: ``True`` for a progress bar, or a callable ``progress(done, total)``.

    Two passes: TF and CameraInfo first, then the sensor topics, each frame decoded only if
    it has a pose (so frames outside the TF span cost no memory). Sonar poses are
    ``T_base_sonar`` in the package's sonar axes, camera poses ``T_base_camera`` in OpenCV
    axes, both interpolated to each frame's time. Raises :class:`RecordingError` for
    unreadable recordings, missing topics / TF frames, or when no frame of a selected stream
    has a pose.
    """
    path = Path(path)
    cfg = config or RosImportConfig()
    if overrides:
        try:
            cfg = RosImportConfig.model_validate({**cfg.model_dump(), **overrides})
        except ValueError as exc:
            raise ConfigError(f"invalid ROS import option(s) {sorted(overrides)}: {exc}") from None
    if progress is True:
        with _progress_bar(f"reading {path.name}") as update:
            return read_recording(path, cfg, progress=update)
    if progress is False:
        progress = None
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
        sonar_topic, cam_topic, info_topic = pick_topics(info, cfg)
        types = {t.topic: t.msgtype for t in info.topics}
        tf_topics = [t.topic for t in info.topics if t.msgtype in defs.TF_TYPES]
        if not tf_topics:
            raise RecordingError(
                f"{path}: the recording has no TF (tf2_msgs/TFMessage on /tf or /tf_static); "
                "sensor poses cannot be computed"
            )
        meta_conns = [c for c in reader.connections if c.topic in {info_topic, *tf_topics}]
        sensor_conns = [c for c in reader.connections if c.topic in {sonar_topic, cam_topic}]
        state = {
            "done": 0,
            "total": sum(c.msgcount for c in meta_conns + sensor_conns),
            "truncated": None,
        }
        origin_ns = int(reader.start_time) if reader.message_count else 0
        # pass 1: transforms and camera calibration
        tf = TransformBuffer(max_gap=cfg.sync.max_tf_gap, tolerance=cfg.sync.tolerance)
        camera_infos: list[Any] = []
        tf_corrupt = 0
        for conn, _t_ns, raw in _iterate(reader, meta_conns, progress, state):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception:
                tf_corrupt += 1
                continue
            if conn.topic == info_topic:
                camera_infos.append(msg)
                continue
            static = conn.topic.rstrip("/").endswith("tf_static")
            for tr in msg.transforms:
                r, q = tr.transform.translation, tr.transform.rotation
                try:
                    tf.add(
                        tr.header.frame_id,
                        tr.child_frame_id,
                        (msgs.stamp_ns(tr.header.stamp) - origin_ns) * 1e-9,
                        (r.x, r.y, r.z),
                        (q.x, q.y, q.z, q.w),
                        static=static,
                    )
                except RecordingError:  # e.g. a frame published as its own parent
                    tf_corrupt += 1
        if tf.stats.messages == 0:
            raise RecordingError(
                f"{path}: the recording's TF topics hold no transform; sensor poses cannot be "
                "computed"
            )
        tf.finalize()
        report: dict[str, Any] = {
            "source": str(path),
            "format": info.storage,
            "ros_version": ros_version,
            "tf_messages": tf.stats.messages,
            "tf_corrupt": tf_corrupt,
            "tf_duplicates": tf.stats.duplicates,
            "tf_out_of_order": tf.stats.out_of_order,
            "tf_reparented": list(tf.stats.reparented),
            "sync": cfg.sync.model_dump(),
        }
        streams: dict[str, _Stream] = {}
        if sonar_topic is not None:
            streams[sonar_topic] = _Stream("sonar", sonar_topic, types[sonar_topic], cfg, tf, path)
            streams[sonar_topic].origin_ns = origin_ns
        if cam_topic is not None:
            if not camera_infos:
                raise RecordingError(f"{path}: the camera info topic {info_topic} is empty")
            calib = msgs.camera_from_info(camera_infos[0], f"{path} {info_topic}", cfg.distortion)
            k0 = msgs.camera_matrix(camera_infos[0])
            changed = sum(
                1 for m in camera_infos[1:] if not np.array_equal(msgs.camera_matrix(m), k0)
            )
            report["camera_model"] = {
                "distortion_model": calib.distortion_model,
                "distortion": calib.distortion.tolist(),
                "undistorted": calib.maps is not None,
                "camera_info_changes": changed,
            }
            streams[cam_topic] = _Stream("camera", cam_topic, types[cam_topic], cfg, tf, path)
            streams[cam_topic].calib = calib
            streams[cam_topic].origin_ns = origin_ns
        # pass 2: sensor frames, posed as they stream by
        base = cfg.base_frame
        for conn, t_ns, raw in _iterate(reader, sensor_conns, progress, state):
            st = streams[conn.topic]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                st.rep.messages += 1
                st.rep.corrupt += 1
                st.rep.note(f"undecodable message at {t_ns * 1e-9:.6f}: {exc}")
                continue
            base = st.add(msg, t_ns, base)
        if progress is not None:
            progress(state["total"], state["total"])
    finally:
        reader.close()

    report["truncated"] = state["truncated"]
    if state["truncated"]:
        warnings.warn(
            f"{path}: the recording is damaged ({state['truncated']}); imported the readable part",
            stacklevel=2,
        )
    acoustic = optical = None
    frames_used: dict[str, str] = {}
    for st in streams.values():
        ds_pass = st.finish()
        frames_used[st.kind] = st.frame or ""
        report[st.kind] = st.rep.as_dict()
        if st.kind == "sonar":
            acoustic = ds_pass
        else:
            optical = ds_pass
    report["base_frame"] = base
    report["frames"] = frames_used
    spans = {}
    for st in streams.values():
        a, b = st.tf_span()
        spans[st.kind] = {
            "frames": [st.frames[0].timestamp, st.frames[-1].timestamp],
            "tf": [a, b] if math.isfinite(a) else None,  # None: a static path, valid always
        }
    if len(spans) == 2:  # how long both sensors saw the scene together
        lo = max(s["frames"][0] for s in spans.values())
        hi = min(s["frames"][1] for s in spans.values())
        spans["overlap_s"] = max(hi - lo, 0.0)
    report["time_spans"] = spans
    calib_out = Calibration()
    if cfg.wrist_frame is not None:
        calib_out = _calibration(streams, cfg.wrist_frame, path)
    for st in streams.values():
        rep = st.rep
        if rep.skipped:
            warnings.warn(
                f"{path}: {st.kind} topic {rep.topic}: skipped {rep.skipped} of {rep.messages} "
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
        calibration=calib_out,
        metadata={
            "source": str(path),
            "format": info.storage,
            "sonar_topic": sonar_topic,
            "camera_topic": cam_topic,
            "import": report,
        },
    )


def _sonar_axes(cfg: RosImportConfig, msgtype: str) -> str:
    if cfg.sonar_axes != "auto":
        return cfg.sonar_axes
    return "projected" if msgtype == defs.PROJECTED_SONAR_IMAGE else "frd"


class _Stream:
    """One sensor topic being imported: stride, clock offset, monotonicity, pose, decoding."""

    def __init__(self, kind: str, topic: str, msgtype: str, cfg, tf: TransformBuffer, path):
        self.kind, self.topic, self.msgtype = kind, topic, msgtype
        self.cfg, self.tf, self.path = cfg, tf, path
        self.rep = StreamReport(topic)
        self.offset = cfg.sync.sonar_offset if kind == "sonar" else cfg.sync.camera_offset
        self.frame: str | None = None
        self.base: str | None = None
        self.T_fix = np.eye(4)
        if kind == "sonar":
            self.T_fix = msgs.axes_transform(_sonar_axes(cfg, msgtype))
        elif cfg.camera_axes == "body":
            self.T_fix[:3, :3] = msgs.BODY_FROM_OPTICAL
        self.calib: msgs.CameraCalibration | None = None
        self.geometry: SonarGeometry | None = None
        self.frames: list = []
        self.times: list[float] = []  # every monotonic sample time (for gaps)
        self.last = -math.inf
        self.origin_ns = 0
        self.first_rel = 0.0
        # RawData: per direction, the bytes not yet parsed, with the msg and time of the
        # chunk they start in
        self._streams: dict[int, tuple[bytes, Any, int]] = {}
        self._payload = b""

    def add(self, msg, t_ns: int, base: str | None) -> str | None:
        if self.msgtype != defs.RAW_DATA:
            return self._add(msg, t_ns, base)
        for first, t0, payload in self._reassemble(msg, t_ns):
            self._payload = payload
            base = self._add(first, t0, base)
        return base

    def _add(self, msg, t_ns: int, base: str | None) -> str | None:
        rep, cfg = self.rep, self.cfg
        rep.messages += 1
        if (rep.messages - 1) % cfg.stride or (
            cfg.max_frames is not None and len(self.frames) >= cfg.max_frames
        ):
            rep.stride_skipped += 1
            return base
        ns, stamp = t_ns, t_ns * 1e-9
        if cfg.use_header_stamp:
            hs = msg.header.stamp
            if hs.sec == 0 and hs.nanosec == 0:
                rep.zero_stamp += 1
            else:
                ns, stamp = msgs.stamp_ns(hs), msgs.stamp_seconds(hs)
        t = stamp + self.offset
        # TF is looked up on the clock relative to the recording start: float64 epoch seconds
        # resolve only ~0.24 us, relative seconds resolve femtoseconds
        t_rel = (ns - self.origin_ns) * 1e-9 + self.offset
        if not (math.isfinite(t_rel) and t_rel > self.last):
            rep.non_monotonic += 1
            return base
        self.last = t_rel
        self.times.append(t)
        if self.frame is None:
            self.frame = (
                (cfg.sonar_frame if self.kind == "sonar" else cfg.camera_frame)
                or msg.header.frame_id
            ).lstrip("/")
            self.base = _resolve_base(self.tf, self.frame, base, self.path)
        T, ok = self.tf.lookup(self.base, self.frame, np.array([t_rel]))
        if not ok[0]:
            rep.outside_tf += 1
            return self.base
        where = f"{self.path} {self.topic} @ {t:.6f}"
        try:
            frame = self._decode(msg, where, t, T[0] @ self.T_fix)
        except RecordingError as exc:
            rep.corrupt += 1
            rep.note(str(exc))
            return self.base
        if frame is not None:
            if not self.frames:
                self.first_rel = t_rel
            frame.index = len(self.frames)
            self.frames.append(frame)
        return self.base

    def _reassemble(self, msg, t_ns: int) -> list[tuple[Any, int, bytes]]:
        """Whole Oculus ping messages from ``apl_msgs/RawData`` chunks.

        A driver publishes the bytes it read from (or sent to) the sonar's socket, a stream
        per ``direction``: one message may span several chunks, and one chunk may end a
        message and start the next. Returns every ping this chunk completes as ``(msg of the
        chunk it started in, that chunk's time, message bytes)``; other messages (fire
        commands, status) and bytes outside any message count as ``other``.
        """
        chunk = bytes(np.asarray(msg.data, dtype=np.uint8))
        key = int(getattr(msg, "direction", 0))
        buf, first, t0 = self._streams.pop(key, (b"", msg, t_ns))
        buf += chunk
        pings: list[tuple[Any, int, bytes]] = []
        pos = 0
        while len(buf) - pos >= 2:
            header = buf[pos : pos + 2] == _OCULUS_MAGIC
            if header and len(buf) - pos < 16:
                break  # the header's rest comes in the next chunk
            need = 16 + int.from_bytes(buf[pos + 10 : pos + 14], "little") if header else 0
            if not header or need > MAX_MESSAGE_BYTES:
                self.rep.other += 1  # not a message: resynchronise on the next header
                nxt = buf.find(_OCULUS_MAGIC, pos + 1)
                pos = nxt if nxt >= 0 else len(buf) - buf.endswith(_OCULUS_MAGIC[:1])
                first, t0 = msg, t_ns
                continue
            if len(buf) - pos < need:
                break  # the rest comes in later chunks
            message, pos = buf[pos : pos + need], pos + need
            if is_ping_message(message):
                pings.append((first, t0, message))
            else:
                self.rep.other += 1  # e.g. fire messages sent to the sonar, status messages
            first, t0 = msg, t_ns  # whatever follows starts in this chunk
        if pos < len(buf):
            self._streams[key] = (buf[pos:], first, t0)
        return pings

    def _decode(self, msg, where: str, t: float, T: np.ndarray):
        cfg = self.cfg
        if self.kind == "camera":
            if self.msgtype == defs.IMAGE:
                img = msgs.decode_image(msg, where)
            else:
                img = msgs.decode_compressed_image(msg, where)
            cam = self.calib.camera
            if img.shape[:2] != (cam.height, cam.width):
                self.rep.geometry_changed += 1
                self.rep.note(
                    f"{where}: image {img.shape[1]}x{img.shape[0]} does not match the "
                    f"CameraInfo {cam.width}x{cam.height}"
                )
                return None
            pose = validate_pose(T, self.path, f"camera pose at t={t:.6f}")
            return CameraFrame(self.calib.apply(img), float(t), pose)
        ap = math.radians(cfg.elevation_aperture_deg or DEFAULT_ELEVATION_DEG)
        if self.msgtype == defs.RAW_DATA:
            ping = parse_ping(self._payload, where)
            g = ping_geometry(ping, ap)
            img = ping.image if ping.image.dtype == np.uint8 else ping.image.astype(np.float32)
        else:
            if self.msgtype == defs.PROJECTED_SONAR_IMAGE:
                scan = msgs.decode_projected_sonar_image(msg, where)
            else:
                scan = msgs.decode_sonar_image(msg, where, cfg.sonar_image_order)
            if cfg.elevation_aperture_deg is None and scan.elevation_beamwidth > 0:
                ap = scan.elevation_beamwidth
            g = msgs.scan_geometry(scan, ap, self.msgtype.split("/")[-1])
            img = scan.image
        if self.geometry is None:
            self.geometry = g
        elif not same_geometry(self.geometry, g):
            self.rep.geometry_changed += 1
            return None
        pose = validate_pose(T, self.path, f"sonar pose at t={t:.6f}")
        return SonarFrame(image=img, timestamp=float(t), pose=pose)

    def tf_span(self) -> tuple[float, float]:
        """TF time span of this sensor's path, in absolute seconds (-inf, inf if static)."""
        a, b = self.tf.time_span(self.frame, self.base)
        o = self.origin_ns * 1e-9
        return (a + o, b + o) if math.isfinite(a) else (a, b)

    def finish(self):
        rep = self.rep
        rep.kept = len(self.frames)
        rep.gaps = [
            (g.start, g.end)
            for g in find_gaps(np.array(self.times), rep.topic, self.cfg.sync.gap_factor)
        ]
        if not self.frames:
            if self.frame is None or not self.times:
                raise RecordingError(
                    f"{self.path}: no usable {self.kind} message on {self.topic} ({_why(rep)})"
                )
            span = self.tf_span()
            hint = "--sonar-offset" if self.kind == "sonar" else "--camera-offset"
            raise RecordingError(
                f"{self.path}: none of the {self.kind} frames on {self.topic} was imported "
                f"({_why(rep)}, {rep.outside_tf} outside the TF span {_fmt_span(span)} of "
                f"{self.base} -> {self.frame}; frame times [{self.times[0]:.3f}, "
                f"{self.times[-1]:.3f}] s; check {hint} or the TF recording)"
            )
        if self.kind == "sonar":
            assert self.geometry is not None
            return AcousticPass(geometry=self.geometry, frames=self.frames)
        return OpticalPass(camera=self.calib.camera, frames=self.frames)


def _resolve_base(tf: TransformBuffer, frame: str, base: str | None, path: Path) -> str:
    if frame not in tf.frames:
        known = ", ".join(sorted(tf.frames))
        raise RecordingError(
            f"{path}: sensor frame {frame!r} is not in TF (frames: {known}); set the frame "
            "option or publish its transform"
        )
    return base if base is not None else tf.root_of(frame)


def _calibration(streams: dict[str, _Stream], wrist: str, path: Path) -> Calibration:
    """Sensor-to-wrist extrinsics from TF at each sensor's first imported frame."""
    cal = Calibration()
    wrist = wrist.lstrip("/")
    for st in streams.values():
        T, ok = st.tf.lookup(wrist, st.frame, np.array([st.first_rel]))
        if not ok[0]:
            warnings.warn(
                f"{path}: no TF from {wrist!r} to {st.frame!r} at the first {st.kind} frame; "
                f"T_wrist_{st.kind} left unset",
                stacklevel=3,
            )
            continue
        if st.kind == "sonar":
            cal.T_wrist_sonar = T[0] @ st.T_fix
        else:
            cal.T_wrist_camera = T[0] @ st.T_fix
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
