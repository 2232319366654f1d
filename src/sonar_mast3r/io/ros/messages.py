"""Decoding of deserialised ROS messages into arrays, cameras and sonar geometries.

Works on the message objects ``rosbags`` deserialises (ROS 1 and ROS 2 flavours: ROS 1
``CameraInfo`` spells its matrices ``D K R P``, ROS 2 ``d k r p``). Every function raises
:class:`~sonar_mast3r.errors.RecordingError` on a message it cannot decode faithfully
(unknown encoding, inconsistent sizes, uncalibrated camera), never returns a guess.

Sonar frame conventions (``sonar_mast3r.io.sonar``: x boresight, y across the fan with
azimuth = atan2(y, x), z across the elevation aperture) versus the message frames:

* ``marine_acoustic_msgs/ProjectedSonarImage``: z forward (fan centre), x up, beams in the
  y-z plane ("projected" axes). Our axes in the message frame: x = +z_msg, y = -y_msg,
  z = +x_msg (a proper rotation; our frame is then x forward, y left, z up).
* ``acoustic_msgs/SonarImage`` and Oculus pings: x forward, y starboard, z down ("frd"),
  azimuth positive to starboard: identical to ours.
* ``"flu"`` (REP-103 body axes, x forward, y left, z up), for drivers that publish Oculus
  bearings in a body frame: a half turn about x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.camera import CameraModel, FisheyeCamera, PinholeCamera
from sonar_mast3r.io.sonar import SonarGeometry

SonarAxes = Literal["projected", "frd", "flu"]

#: Rotation taking our sonar axes into each message frame's axes (columns = our axes).
SONAR_AXES: dict[str, np.ndarray] = {
    "projected": np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]),
    "frd": np.eye(3),
    "flu": np.diag([1.0, -1.0, -1.0]),
}

#: Rotation taking the OpenCV optical axes into a REP-103 body camera frame (x fwd, y left, z up).
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_SONAR_DTYPES = {
    0: "u1",
    1: "i1",
    2: "u2",
    3: "i2",
    4: "u4",
    5: "i4",
    6: "u8",
    7: "i8",
    8: "f4",
    9: "f8",
}


def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (or ROS 1 time) -> integer nanoseconds (exact)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_seconds(stamp: Any) -> float:
    """``builtin_interfaces/Time`` (or ROS 1 time) -> float64 seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def axes_transform(axes: str) -> np.ndarray:
    """4x4 transform ``T_msgframe_ours`` for a sonar axes convention name."""
    if axes not in SONAR_AXES:
        raise RecordingError(
            f"unknown sonar axes convention {axes!r} (known: {sorted(SONAR_AXES)})"
        )
    T = np.eye(4)
    T[:3, :3] = SONAR_AXES[axes]
    return T


# ---------------------------------------------------------------------------------------
# sonar


@dataclass(eq=False)
class SonarScan:
    """A decoded sonar message: polar image and its geometry tables."""

    image: np.ndarray
    """(n_ranges, n_beams) uint8 or float32, row 0 nearest, columns by increasing azimuth."""
    azimuths: np.ndarray
    """(n_beams,) float64 radians in our sonar frame, increasing."""
    ranges: np.ndarray
    """(n_ranges,) float64 metres, increasing."""
    frequency: float = 0.0
    elevation_beamwidth: float = 0.0
    """Vertical aperture (radians) if the message states it (``SonarImage``), else 0."""


def _as_intensity(a: np.ndarray) -> np.ndarray:
    """uint8 stays uint8 (exact); anything else becomes float32 (exact for <= 24-bit ints)."""
    return a.astype(np.uint8, copy=True) if a.dtype == np.uint8 else a.astype(np.float32)


def _sorted_scan(image: np.ndarray, az: np.ndarray, ranges: np.ndarray, where: str, freq: float):
    if az.size == 0 or ranges.size == 0:
        raise RecordingError(f"{where}: empty sonar image ({ranges.size} ranges x {az.size} beams)")
    if az.size > 1:
        d = np.diff(az)
        if np.all(d < 0):
            az, image = az[::-1], image[:, ::-1]
        elif not np.all(d > 0):
            raise RecordingError(f"{where}: beam azimuths are not strictly monotonic")
    if ranges.size > 1 and not np.all(np.diff(ranges) > 0):
        raise RecordingError(f"{where}: range bins are not strictly increasing")
    if not (np.all(np.isfinite(az)) and np.all(np.isfinite(ranges))):
        raise RecordingError(f"{where}: NaN or infinite beam angles / ranges")
    return SonarScan(_as_intensity(np.ascontiguousarray(image)), az.copy(), ranges.copy(), freq)


def decode_projected_sonar_image(msg: Any, where: str) -> SonarScan:
    """``marine_acoustic_msgs/ProjectedSonarImage`` -> :class:`SonarScan` (our sonar axes)."""
    img = msg.image
    if int(img.dtype) not in _SONAR_DTYPES:
        raise RecordingError(f"{where}: unknown sonar image dtype {img.dtype}")
    dt = np.dtype(_SONAR_DTYPES[int(img.dtype)]).newbyteorder(">" if img.is_bigendian else "<")
    n_beams = int(img.beam_count)
    dirs = msg.beam_directions
    if n_beams == 0 or len(dirs) != n_beams:
        raise RecordingError(
            f"{where}: beam_count {n_beams} does not match {len(dirs)} beam_directions"
        )
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    raw = np.asarray(img.data, dtype=np.uint8)
    if raw.size != ranges.size * n_beams * dt.itemsize:
        raise RecordingError(
            f"{where}: {raw.size} data bytes, expected {ranges.size} ranges x {n_beams} beams x "
            f"{dt.itemsize} bytes"
        )
    image = raw.view(dt).reshape(ranges.size, n_beams)
    d = np.array([[v.x, v.y, v.z] for v in dirs], dtype=np.float64)
    ours = d @ SONAR_AXES["projected"]  # row vectors: ours = R^T d
    az = np.arctan2(ours[:, 1], ours[:, 0])
    return _sorted_scan(image, az, ranges, where, float(msg.ping_info.frequency))


def decode_sonar_image(
    msg: Any, where: str, order: Literal["range_major", "beam_major"] = "range_major"
) -> SonarScan:
    """``acoustic_msgs/SonarImage`` -> :class:`SonarScan`.

    The specification's wording on the intensity order changed between revisions;
    ``order="range_major"`` reads one row per range bin (the layout of Oculus images and of
    ``ProjectedSonarImage``), ``"beam_major"`` one row per beam.
    """
    size = int(msg.data_size)
    kinds = {1: "u1", 2: "u2", 4: "u4"}
    if size not in kinds:
        raise RecordingError(f"{where}: unsupported SonarImage data_size {size} (1, 2 or 4)")
    dt = np.dtype(kinds[size]).newbyteorder(">" if msg.is_bigendian else "<")
    az = np.asarray(msg.azimuth_angles, dtype=np.float64)
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    raw = np.asarray(msg.intensities, dtype=np.uint8)
    if az.size == 0 or raw.size != az.size * ranges.size * size:
        raise RecordingError(
            f"{where}: {raw.size} intensity bytes, expected {ranges.size} ranges x {az.size} "
            f"beams x {size} bytes"
        )
    vals = raw.view(dt)
    if order == "range_major":
        image = vals.reshape(ranges.size, az.size)
    else:
        image = vals.reshape(az.size, ranges.size).T
    scan = _sorted_scan(image, az, ranges, where, float(msg.frequency))
    ew = float(getattr(msg, "elevation_beamwidth", 0.0))
    scan.elevation_beamwidth = ew if math.isfinite(ew) and 0 < ew < math.pi else 0.0
    return scan


def scan_geometry(scan: SonarScan, elevation_aperture: float, model: str) -> SonarGeometry:
    """Polar :class:`SonarGeometry` with the scan's explicit beam and range tables."""
    az, r = scan.azimuths, scan.ranges
    step_a = float(np.median(np.diff(az))) if az.size > 1 else math.radians(1.0)
    step_r = float(np.median(np.diff(r))) if r.size > 1 else float(r[0]) if r.size else 1.0
    return SonarGeometry(
        min_range=max(float(r[0]) - 0.5 * step_r, 0.0),
        max_range=float(r[-1]) + 0.5 * step_r,
        n_beams=int(az.size),
        n_ranges=int(r.size),
        azimuth_fov=float(az[-1] - az[0] + step_a),
        elevation_aperture=elevation_aperture,
        layout="polar",
        frequency_hz=scan.frequency if scan.frequency > 0 else None,  # 0 or NaN: not set
        model=model,
        beam_angles_table=az.copy(),
        ranges_table=r.copy(),
    )


# ---------------------------------------------------------------------------------------
# camera


@dataclass(eq=False)
class CameraCalibration:
    """Camera model from a ``CameraInfo`` and, if distorted, the undistortion maps."""

    camera: CameraModel
    distortion_model: str
    distortion: np.ndarray
    maps: tuple[np.ndarray, np.ndarray] | None = None
    """``cv2.remap`` maps that turn a raw image into the ideal pinhole ``camera``'s image."""

    def apply(self, image: np.ndarray) -> np.ndarray:
        if self.maps is None:
            return image
        import cv2

        return cv2.remap(image, self.maps[0], self.maps[1], cv2.INTER_LINEAR)


def camera_matrix(msg: Any) -> np.ndarray:
    """The (9,) ``K`` of a ROS 1 or ROS 2 ``CameraInfo``."""
    return np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(-1)


def _field(msg: Any, *names: str) -> Any:
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise RecordingError(f"CameraInfo has none of the fields {names}")


def camera_from_info(
    msg: Any, where: str, distortion: Literal["undistort", "ignore"] = "undistort"
) -> CameraCalibration:
    """``sensor_msgs/CameraInfo`` -> camera model.

    * ``plumb_bob`` / ``rational_polynomial``: :class:`PinholeCamera` from ``K``. Non-zero
      distortion is removed by remapping each image to the same ``K``
      (``distortion="undistort"``, the default; the coefficients go into the import report),
      or dropped on request (``"ignore"``).
    * ``equidistant`` / ``fisheye`` / ``kannala_brandt``: :class:`FisheyeCamera` with
      ``k = D[:4]`` (OpenCV's fisheye model is ROS's equidistant model).

    Binning divides the intrinsics; a region of interest shifts the principal point.
    """
    K = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(-1)
    D = np.asarray(_field(msg, "d", "D"), dtype=np.float64).reshape(-1)
    if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
        raise RecordingError(f"{where}: camera is uncalibrated (K = {K.tolist()})")
    if not np.all(np.isfinite(D)):
        raise RecordingError(f"{where}: NaN or infinite distortion coefficients")
    w, h = int(msg.width), int(msg.height)
    if w <= 0 or h <= 0:
        raise RecordingError(f"{where}: invalid CameraInfo size {w}x{h}")
    fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    roi = msg.roi
    if int(roi.width) > 0 and int(roi.height) > 0 and (int(roi.width), int(roi.height)) != (w, h):
        cx, cy = cx - int(roi.x_offset), cy - int(roi.y_offset)
        w, h = int(roi.width), int(roi.height)
    if bx > 1 or by > 1:
        fx, fy, cx, cy = fx / bx, fy / by, (cx + 0.5) / bx - 0.5, (cy + 0.5) / by - 0.5
        w, h = w // bx, h // by
    model = str(msg.distortion_model).strip().lower()
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        k = np.zeros(4)
        k[: min(4, D.size)] = D[:4]
        cam: CameraModel = FisheyeCamera(w, h, fx, fy, cx, cy, tuple(float(v) for v in k))
        return CameraCalibration(cam, model, D)
    if model not in ("plumb_bob", "rational_polynomial", ""):
        raise RecordingError(
            f"{where}: unsupported distortion model {msg.distortion_model!r} "
            "(supported: plumb_bob, rational_polynomial, equidistant)"
        )
    pin = PinholeCamera(w, h, fx, fy, cx, cy)
    if not np.any(D != 0) or distortion == "ignore":
        return CameraCalibration(pin, model or "plumb_bob", D)
    import cv2

    Kn = pin.K
    m1, m2 = cv2.initUndistortRectifyMap(Kn, D, None, Kn, (w, h), cv2.CV_32FC1)
    return CameraCalibration(pin, model, D, (m1, m2))


_BAYER = {
    "bayer_rggb8": "COLOR_BayerBG2RGB",
    "bayer_bggr8": "COLOR_BayerRG2RGB",
    "bayer_gbrg8": "COLOR_BayerGR2RGB",
    "bayer_grbg8": "COLOR_BayerGB2RGB",
}


def decode_image(msg: Any, where: str) -> np.ndarray:
    """``sensor_msgs/Image`` -> uint8 RGB (H, W, 3).

    Encodings: rgb8, bgr8, rgba8, bgra8, mono8 / 8UC1, 8UC3 (read as bgr8), bayer_*8.
    Anything else (16-bit, float, depth) raises :class:`RecordingError`.
    """
    enc = str(msg.encoding).strip().lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1}
    channels.update({k: 1 for k in _BAYER})
    if enc not in channels:
        raise RecordingError(
            f"{where}: unsupported image encoding {msg.encoding!r} (supported: "
            "rgb8, bgr8, rgba8, bgra8, mono8, bayer_*8)"
        )
    c = channels[enc]
    raw = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * c or raw.size < step * h:
        raise RecordingError(
            f"{where}: image {w}x{h} with step {step} needs {step * h} bytes, has {raw.size}"
        )
    rows = raw[: step * h].reshape(h, step)
    if step != w * c:
        rows = rows[:, : w * c]
    img = np.ascontiguousarray(rows).reshape(h, w, c)  # (a copy only if rows are padded)
    if enc == "rgb8":
        return img.copy() if np.shares_memory(img, raw) else img
    import cv2  # its colour conversions are several times faster than numpy's strided copies

    codes = {
        "bgr8": cv2.COLOR_BGR2RGB,
        "8uc3": cv2.COLOR_BGR2RGB,
        "rgba8": cv2.COLOR_RGBA2RGB,
        "bgra8": cv2.COLOR_BGRA2RGB,
        "mono8": cv2.COLOR_GRAY2RGB,
        "8uc1": cv2.COLOR_GRAY2RGB,
    }
    code = getattr(cv2, _BAYER[enc]) if enc in _BAYER else codes[enc]
    return cv2.cvtColor(img if c > 1 else img[..., 0], code)


def decode_compressed_image(msg: Any, where: str) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (JPEG, PNG, ...) -> uint8 RGB (H, W, 3)."""
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise RecordingError(f"{where}: compressed depth images are not camera images ({fmt!r})")
    import cv2

    buf = np.asarray(msg.data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise RecordingError(f"{where}: cannot decode the compressed image (format {fmt!r})")
    return img[..., ::-1].copy()
