"""Writers of small synthetic ROS recordings (all three storage formats) for the import tests.

The scene: a wrist frame moving in ``world`` with a translation linear in time and a rotation
about a fixed axis at a constant rate (so linear / SLERP interpolation reproduces it exactly),
a sonar and a camera rigidly mounted on the wrist (``/tf_static``), a sonar topic at 10 Hz and
a camera topic at 5 Hz. :class:`BagSpec` says what goes in; :func:`write_bag` returns the
ground truth (stamps, images, expected poses) that the reader must reproduce.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sonar_mast3r.io.oculus import encode_ping
from sonar_mast3r.io.ros.messages import BODY_FROM_OPTICAL, SONAR_AXES
from sonar_mast3r.io.ros.msgdefs import build_typestore

T0 = 1_700_000_000  # epoch seconds of the recording start
AXIS = np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9])
RATE = 0.7  # rad/s about AXIS
VEL = np.array([0.10, -0.05, 0.02])  # m/s
P0 = np.array([0.3, 0.1, 0.5])

T_WRIST_SONAR = np.eye(4)
T_WRIST_SONAR[:3, :3] = Rotation.from_euler("xyz", [5, -10, 15], degrees=True).as_matrix()
T_WRIST_SONAR[:3, 3] = [0.08, 0.01, -0.02]
T_WRIST_CAMERA = np.eye(4)
T_WRIST_CAMERA[:3, :3] = Rotation.from_euler("xyz", [-120, 3, 90], degrees=True).as_matrix()
T_WRIST_CAMERA[:3, 3] = [0.02, -0.05, -0.06]


def wrist_pose(t: float) -> np.ndarray:
    """``T_world_wrist`` at ``t`` seconds after :data:`T0`."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(AXIS * RATE * t).as_matrix()
    T[:3, 3] = P0 + VEL * t
    return T


@dataclass
class BagSpec:
    storage: str = "mcap"  # "rosbag1", "sqlite3", "mcap"
    sonar: str | None = "projected"  # "projected", "sonar_image", "raw", None
    camera: str | None = "image"  # "image", "compressed", None
    encoding: str = "rgb8"
    n_sonar: int = 10
    n_camera: int = 4
    sonar_t: tuple[float, float] = (0.1, 1.9)
    camera_t: tuple[float, float] = (0.2, 1.8)
    tf_t: tuple[float, float] = (0.0, 2.0)
    tf_rate: float = 20.0
    with_tf: bool = True
    distortion: str = "plumb_bob"
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    sonar_16bit: bool = False
    compression: str | None = None
    camera_info: bool = True
    raw_chunks: int = 1
    """Oculus pings split over this many RawData messages (as a socket reader may publish)."""
    """rosbag1: "bz2" / "lz4" chunks; rosbag2: "file" / "message" zstd."""
    targets: bool = False
    """Images are black but for one bright point target (sonar and camera each have one) put
    where the message specifications say it appears: checks the frame conventions end to end."""
    shuffle_sonar_stamps: bool = False
    camera_frame: str = "camera_optical"
    extra_sonar_topic: bool = False
    receive_delay: float = 0.0
    """Sensor messages (sonar, camera, CameraInfo) reach the bag this many seconds after their
    header stamp (TF arrives on time): header stamps and receive times differ."""
    camera_info_topic: str = "/camera/camera_info"
    decoy_camera_info: str | None = None
    """Another CameraInfo topic, with other intrinsics (focal lengths doubled)."""


@dataclass
class BagTruth:
    path: Path
    sonar_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sonar_images: list[np.ndarray] = field(default_factory=list)
    sonar_poses: list[np.ndarray] = field(default_factory=list)
    azimuths: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ranges: np.ndarray = field(default_factory=lambda: np.zeros(0))
    camera_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    camera_images: list[np.ndarray] = field(default_factory=list)
    camera_poses: list[np.ndarray] = field(default_factory=list)
    K: tuple[float, float, float, float] = (60.0, 62.0, 31.5, 23.5)
    sonar_target: np.ndarray | None = None
    """World point drawn into the sonar images (``targets=True``)."""
    camera_target: np.ndarray | None = None
    size: tuple[int, int] = (64, 48)


def _time(store, t: float):
    sec = int(np.floor(t))
    return store.types["builtin_interfaces/msg/Time"](sec=T0 + sec, nanosec=round((t - sec) * 1e9))


def _stamp_s(t: float) -> float:
    sec = int(np.floor(t))
    return float(T0 + sec) + float(round((t - sec) * 1e9)) * 1e-9


def _header(store, ros1: bool, t: float, frame: str):
    H = store.types["std_msgs/msg/Header"]
    if ros1:
        return H(seq=0, stamp=_time(store, t), frame_id=frame)
    return H(stamp=_time(store, t), frame_id=frame)


def _tfmsg(store, ros1: bool, items: list[tuple[float, str, str, np.ndarray]]):
    Ty = store.types
    out = []
    for t, parent, child, T in items:
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        out.append(
            Ty["geometry_msgs/msg/TransformStamped"](
                header=_header(store, ros1, t, parent),
                child_frame_id=child,
                transform=Ty["geometry_msgs/msg/Transform"](
                    translation=Ty["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                    rotation=Ty["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
        )
    return Ty["tf2_msgs/msg/TFMessage"](transforms=out)


def _camera_info(store, ros1: bool, t: float, spec: BagSpec, truth: BagTruth, K=None):
    fx, fy, cx, cy = K or truth.K
    w, h = truth.size
    K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    R = np.eye(3).reshape(-1)
    P = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    Dv = np.asarray(spec.D, dtype=np.float64)
    roi = store.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    mats = {"D": Dv, "K": K, "R": R, "P": P} if ros1 else {"d": Dv, "k": K, "r": R, "p": P}
    return store.types["sensor_msgs/msg/CameraInfo"](
        header=_header(store, ros1, t, spec.camera_frame),
        height=h,
        width=w,
        distortion_model=spec.distortion,
        binning_x=0,
        binning_y=0,
        roi=roi,
        **mats,
    )


def _open_writer(path: Path, storage: str, compression: str | None = None):
    if storage == "rosbag1":
        from rosbags.rosbag1 import Writer

        w1 = Writer(path)
        if compression:
            w1.set_compression(Writer.CompressionFormat[compression.upper()])
        return w1
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w2 = Writer(path, version=9, storage_plugin=plugin)
    if compression:  # "file" or "message" (zstd)
        w2.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    return w2


def write_bag(dest: Path, spec: BagSpec, rng_seed: int = 0) -> BagTruth:
    """Write a recording under ``dest`` and return what the reader must get back."""
    ros1 = spec.storage == "rosbag1"
    store = build_typestore(1 if ros1 else 2)
    path = dest / ("rec.bag" if ros1 else f"rec_{spec.storage}")
    truth = BagTruth(path)
    rng = np.random.default_rng(rng_seed)
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    msgs: list[tuple[float, str, str, object]] = []  # (bag time, topic, type, msg)

    if spec.with_tf:
        for t in np.arange(spec.tf_t[0], spec.tf_t[1] + 1e-9, 1.0 / spec.tf_rate):
            msgs.append(
                (
                    t,
                    "/tf",
                    "tf2_msgs/msg/TFMessage",
                    _tfmsg(store, ros1, [(float(t), "world", "wrist", wrist_pose(float(t)))]),
                )
            )
        msgs.append(
            (
                spec.tf_t[0],
                "/tf_static",
                "tf2_msgs/msg/TFMessage",
                _tfmsg(
                    store,
                    ros1,
                    [
                        (spec.tf_t[0], "wrist", "sonar", T_WRIST_SONAR),
                        (spec.tf_t[0], "wrist", spec.camera_frame, T_WRIST_CAMERA),
                    ],
                ),
            )
        )

    n_r, n_b = 40, 24
    az = np.deg2rad(np.linspace(-60, 60, n_b))
    ranges = (np.arange(n_r) + 0.5) * 0.05
    truth.azimuths, truth.ranges = az, ranges
    if spec.sonar is not None:
        ts = np.linspace(*spec.sonar_t, spec.n_sonar)
        axes = "projected" if spec.sonar == "projected" else "frd"
        fix = np.eye(4)
        fix[:3, :3] = SONAR_AXES[axes]
        stamps = ts.copy()
        if spec.shuffle_sonar_stamps:
            stamps[3], stamps[4] = stamps[4], stamps[3]  # one step backwards in time
        for i, t in enumerate(stamps):
            dtype = np.uint16 if spec.sonar_16bit else np.uint8
            hi = 4000 if spec.sonar_16bit else 255
            img = rng.integers(0, hi, (n_r, n_b)).astype(dtype)
            if spec.targets:
                truth.sonar_target = _sonar_target(spec.sonar)
                img = _draw_sonar_target(spec.sonar, float(t), truth.sonar_target, az, ranges)
            msg, mtype = _sonar_msg(store, ros1, spec, float(t), img, az, ranges, i)
            if spec.sonar == "raw" and spec.raw_chunks > 1:
                # what a socket reader publishes: a fire command out, the ping in pieces
                Raw = store.types["apl_msgs/msg/RawData"]
                fire = np.frombuffer(struct.pack("<HHHHHIH", 0x4F53, 0, 0, 0x15, 2, 0, 0), np.uint8)
                msgs.append(
                    (
                        float(ts[i]) - 1e-3,
                        "/sonar/image",
                        mtype,
                        Raw(header=msg.header, direction=0, data=fire),
                    )
                )
                for k, part in enumerate(np.array_split(msg.data, spec.raw_chunks)):
                    msgs.append(
                        (
                            float(ts[i]) + 1e-6 * k,
                            "/sonar/image",
                            mtype,
                            Raw(header=msg.header, direction=1, data=part),
                        )
                    )
            else:
                msgs.append((float(ts[i]), "/sonar/image", mtype, msg))  # received in order
            truth.sonar_images.append(img)
            truth.sonar_poses.append(wrist_pose(float(t)) @ T_WRIST_SONAR @ fix)
        truth.sonar_t = np.array([_stamp_s(float(t)) for t in stamps])
        if spec.extra_sonar_topic:
            msg, mtype = _sonar_msg(store, ros1, spec, float(ts[0]), img, az, ranges, 0)
            msgs.append((float(ts[0]), "/sonar2/image", mtype, msg))
    if spec.camera is not None:
        tc = np.linspace(*spec.camera_t, spec.n_camera)
        w, h = truth.size
        fix = np.eye(4)
        if spec.camera_frame.endswith("link"):
            fix[:3, :3] = BODY_FROM_OPTICAL
        for t in tc:
            rgb = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
            if spec.targets:
                truth.camera_target = _camera_target()
                rgb = _draw_camera_target(float(t), truth.camera_target, truth.K, (w, h))
            if spec.camera == "compressed":
                import cv2

                rgb = cv2.GaussianBlur(rgb, (5, 5), 2)
                ok, buf = cv2.imencode(".png", rgb[..., ::-1])
                assert ok
                msg = store.types["sensor_msgs/msg/CompressedImage"](
                    header=_header(store, ros1, float(t), spec.camera_frame),
                    format="png",
                    data=buf.reshape(-1),
                )
                mtype = "sensor_msgs/msg/CompressedImage"
                topic = "/camera/image_raw/compressed"
            else:
                data, step = _encode(rgb, spec.encoding)
                msg = store.types["sensor_msgs/msg/Image"](
                    header=_header(store, ros1, float(t), spec.camera_frame),
                    height=h,
                    width=w,
                    encoding=spec.encoding,
                    is_bigendian=0,
                    step=step,
                    data=data,
                )
                mtype = "sensor_msgs/msg/Image"
                topic = "/camera/image_raw"
            if spec.encoding == "mono8":
                rgb = np.repeat(rgb[..., :1], 3, axis=2)
            msgs.append((float(t), topic, mtype, msg))
            truth.camera_images.append(rgb)
            truth.camera_poses.append(wrist_pose(float(t)) @ T_WRIST_CAMERA @ fix)
        truth.camera_t = np.array([_stamp_s(float(t)) for t in tc])
        msgs.append(
            (
                float(tc[0]) if spec.camera_info else -1.0,
                spec.camera_info_topic,
                "sensor_msgs/msg/CameraInfo",
                _camera_info(store, ros1, float(tc[0]), spec, truth),
            )
        )
        if spec.decoy_camera_info:
            fx, fy, cx, cy = truth.K
            msgs.append(
                (
                    float(tc[0]),
                    spec.decoy_camera_info,
                    "sensor_msgs/msg/CameraInfo",
                    _camera_info(store, ros1, float(tc[0]), spec, truth, (2 * fx, 2 * fy, cx, cy)),
                )
            )

    msgs = [m for m in msgs if m[0] >= 0]  # (-1: a message left out)
    if spec.receive_delay:
        msgs = [(t + spec.receive_delay * (not m.startswith("/tf")), m, *r) for t, m, *r in msgs]
    msgs.sort(key=lambda m: m[0])
    conns = {}
    with _open_writer(path, spec.storage, spec.compression) as writer:
        for t, topic, mtype, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, mtype, typestore=store)
            writer.write(conns[topic], round((T0 + t) * 1e9), bytes(ser(msg, mtype)))
    return truth


def _encode(rgb: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    h, w, _ = rgb.shape
    if encoding == "rgb8":
        a = rgb
    elif encoding == "bgr8":
        a = rgb[..., ::-1]
    elif encoding == "rgba8":
        a = np.concatenate([rgb, np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding == "mono8":
        a = rgb[..., :1]
    else:
        raise ValueError(encoding)
    a = np.ascontiguousarray(a).reshape(h, -1)
    pad = np.zeros((h, 3), np.uint8)  # a row stride larger than the pixels: readers must honour it
    a = np.concatenate([a, pad], axis=1)
    return a.reshape(-1), a.shape[1]


def _sonar_msg(store, ros1, spec, t, img, az, ranges, i):
    Ty = store.types
    hdr = _header(store, ros1, t, "sonar")
    if spec.sonar == "projected":
        dirs = [Ty["geometry_msgs/msg/Vector3"](x=0.0, y=-np.sin(a), z=np.cos(a)) for a in az]
        data = img.astype(img.dtype.newbyteorder("<")).view(np.uint8).reshape(-1)
        msg = Ty["marine_acoustic_msgs/msg/ProjectedSonarImage"](
            header=hdr,
            ping_info=Ty["marine_acoustic_msgs/msg/PingInfo"](
                frequency=1.2e6,
                sound_speed=1500.0,
                tx_beamwidths=np.zeros(0, np.float32),
                rx_beamwidths=np.zeros(0, np.float32),
            ),
            beam_directions=dirs,
            ranges=ranges.astype(np.float32),
            image=Ty["marine_acoustic_msgs/msg/SonarImageData"](
                is_bigendian=False,
                dtype=2 if img.dtype == np.uint16 else 0,
                beam_count=img.shape[1],
                data=data,
            ),
        )
        return msg, "marine_acoustic_msgs/msg/ProjectedSonarImage"
    if spec.sonar == "sonar_image":
        data = img.astype(img.dtype.newbyteorder("<")).view(np.uint8).reshape(-1)
        msg = Ty["acoustic_msgs/msg/SonarImage"](
            header=hdr,
            frequency=1.2e6,
            sound_speed=1500.0,
            azimuth_beamwidth=0.01,
            elevation_beamwidth=0.35,
            azimuth_angles=az.astype(np.float32),
            elevation_angles=np.zeros(0, np.float32),
            ranges=ranges.astype(np.float32),
            is_bigendian=False,
            data_size=img.dtype.itemsize,
            intensities=data,
        )
        return msg, "acoustic_msgs/msg/SonarImage"
    raw = encode_ping(img, np.rad2deg(az), 0.05, version=2, ping_id=i)
    msg = Ty["apl_msgs/msg/RawData"](
        header=hdr, direction=1, data=np.frombuffer(raw, dtype=np.uint8)
    )
    return msg, "apl_msgs/msg/RawData"


def _sonar_target(kind: str) -> np.ndarray:
    """A world point in front of the sonar at t = 1 s, in that message type's frame axes."""
    local = np.array([0.05, 0.3, 1.0]) if kind == "projected" else np.array([1.0, 0.3, 0.05])
    return (wrist_pose(1.0) @ T_WRIST_SONAR @ np.append(local, 1.0))[:3]


def _draw_sonar_target(kind, t, p_w, az, ranges) -> np.ndarray:
    """The image a sonar publishing ``kind`` messages would show, from the specifications alone.

    ``projected``: beams lie in the message frame's y-z plane with direction
    (0, -sin a, cos a); the target falls in the beam nearest to its y-z direction.
    ``frd`` (SonarImage, Oculus): azimuth is the rotation about z, positive towards +y.
    """
    p = np.linalg.inv(wrist_pose(t) @ T_WRIST_SONAR) @ np.append(p_w, 1.0)
    img = np.zeros((ranges.size, az.size), np.uint8)
    if kind == "projected":
        dirs = np.stack([np.zeros_like(az), -np.sin(az), np.cos(az)], 1)
        v = np.array([0.0, p[1], p[2]])
        b = int(np.argmax(dirs @ (v / np.linalg.norm(v))))
        a_t = np.arccos(np.clip(dirs[b] @ (v / np.linalg.norm(v)), -1, 1))
    else:
        a = np.arctan2(p[1], p[0])
        b = int(np.argmin(np.abs(az - a)))
        a_t = abs(az[b] - a)
    r = np.linalg.norm(p[:3])
    k = int(np.argmin(np.abs(ranges - r)))
    if a_t < np.diff(az).mean() and abs(ranges[k] - r) < 0.05:  # inside the fan
        img[k, b] = 255
    return img


def _camera_target() -> np.ndarray:
    return (wrist_pose(1.0) @ T_WRIST_CAMERA @ np.array([0.05, -0.03, 0.5, 1.0]))[:3]


def _draw_camera_target(t, p_w, K, size) -> np.ndarray:
    """OpenCV pinhole projection of ``p_w`` from the optical TF frame (x right, y down)."""
    fx, fy, cx, cy = K
    w, h = size
    p = np.linalg.inv(wrist_pose(t) @ T_WRIST_CAMERA) @ np.append(p_w, 1.0)
    img = np.zeros((h, w, 3), np.uint8)
    if p[2] > 0:
        u, v = round(fx * p[0] / p[2] + cx), round(fy * p[1] / p[2] + cy)
        if 0 <= u < w and 0 <= v < h:
            img[v, u] = 255
    return img
