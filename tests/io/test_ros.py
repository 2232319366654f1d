"""ROS recording import: exact round trips through all three storage formats, and bad input."""

from __future__ import annotations

import sqlite3
import warnings

import numpy as np
import pytest

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.camera import FisheyeCamera, PinholeCamera
from sonar_mast3r.io.ros import RosImportConfig, inspect_recording, read_recording
from tests.io.test_ros_helpers import (
    T0,
    T_WRIST_CAMERA,
    T_WRIST_SONAR,
    BagSpec,
    _tfmsg,
    wrist_pose,
    write_bag,
)


def _read(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean recording imports without any warning
        return read_recording(path, **kw)


def _check_exact(ds, truth, sonar=True, camera=True):
    if sonar:
        a = ds.acoustic
        assert len(a.frames) == len(truth.sonar_images)
        np.testing.assert_array_equal(a.timestamps(), truth.sonar_t)
        for f, img, T in zip(a.frames, truth.sonar_images, truth.sonar_poses, strict=True):
            assert f.image.dtype == (np.uint8 if img.dtype == np.uint8 else np.float32)
            np.testing.assert_array_equal(f.image, img)
            np.testing.assert_allclose(f.pose, T, atol=1e-12)
        assert a.geometry.layout == "polar"
        assert a.geometry.image_shape() == truth.sonar_images[0].shape
    if camera:
        o = ds.optical
        assert len(o.frames) == len(truth.camera_images)
        np.testing.assert_array_equal(o.timestamps(), truth.camera_t)
        for f, img, T in zip(o.frames, truth.camera_images, truth.camera_poses, strict=True):
            assert f.image.dtype == np.uint8 and f.image.shape == img.shape
            np.testing.assert_array_equal(f.image, img)
            np.testing.assert_allclose(f.pose, T, atol=1e-12)


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap"])
def test_round_trip_all_storage_formats(bag, storage):
    truth = bag(storage=storage, sonar="projected")
    ds = _read(truth.path)
    _check_exact(ds, truth)
    g = ds.acoustic.geometry
    np.testing.assert_allclose(g.beam_angles(), truth.azimuths, atol=1e-6)
    np.testing.assert_allclose(g.ranges(), truth.ranges, atol=1e-6)
    assert ds.optical.camera == PinholeCamera(64, 48, 60.0, 62.0, 31.5, 23.5)
    rep = ds.metadata["import"]
    assert rep["base_frame"] == "world"
    assert rep["frames"] == {"sonar": "sonar", "camera": "camera_optical"}
    assert rep["sonar"]["kept"] == 10 and rep["sonar"]["outside_tf"] == 0
    spans = rep["time_spans"]
    assert spans["sonar"]["frames"] == [truth.sonar_t[0], truth.sonar_t[-1]]
    assert spans["overlap_s"] == pytest.approx(truth.camera_t[-1] - truth.camera_t[0])
    info = inspect_recording(truth.path)
    assert {t.topic for t in info.topics} >= {"/tf", "/tf_static", "/sonar/image"}


@pytest.mark.parametrize(
    ("storage", "compression"),
    [("rosbag1", "lz4"), ("rosbag1", "bz2"), ("mcap", "message"), ("sqlite3", "file")],
)
def test_compressed_recordings(tmp_path, storage, compression):
    spec = BagSpec(storage=storage, compression=compression, n_sonar=3, n_camera=2, tf_rate=5.0)
    truth = write_bag(tmp_path, spec)
    _check_exact(_read(truth.path), truth)


@pytest.mark.parametrize(
    ("sonar", "storage", "bits16"),
    [("sonar_image", "mcap", False), ("raw", "rosbag1", False), ("projected", "sqlite3", True)],
)
def test_sonar_message_types(bag, sonar, storage, bits16):
    truth = bag(storage=storage, sonar=sonar, sonar_16bit=bits16, raw_chunks=3 * (sonar == "raw"))
    ds = _read(truth.path, skip_camera=True)
    assert ds.optical is None
    _check_exact(ds, truth, camera=False)
    tol = 1e-4 if sonar == "raw" else 1e-6  # Oculus bearings are stored at 0.01 degree
    np.testing.assert_allclose(ds.acoustic.geometry.beam_angles(), truth.azimuths, atol=tol)
    # SonarImage states its vertical aperture (0.35 rad here); others get the default 20 deg
    ap = ds.acoustic.geometry.elevation_aperture
    assert ap == pytest.approx(0.35 if sonar == "sonar_image" else np.deg2rad(20.0), rel=1e-6)
    if sonar == "raw":  # pings arrived in 3 chunks each, after a fire message each
        assert ds.metadata["import"]["sonar"]["other"] == 10


@pytest.mark.parametrize(
    ("camera", "encoding", "storage"),
    [
        ("compressed", "rgb8", "rosbag1"),
        ("image", "bgr8", "mcap"),
        ("image", "mono8", "sqlite3"),
        ("image", "rgba8", "mcap"),
    ],
)
def test_camera_encodings(bag, camera, encoding, storage):
    spec = dict(storage=storage, sonar=None, camera=camera, encoding=encoding)
    truth = bag(**spec)
    ds = _read(truth.path)
    assert ds.acoustic is None
    _check_exact(ds, truth, sonar=False)


@pytest.mark.parametrize(
    ("sonar", "storage"), [("projected", "mcap"), ("sonar_image", "sqlite3"), ("raw", "rosbag1")]
)
def test_frame_conventions_put_targets_where_they_are(bag, sonar, storage):
    """A point target drawn per the message specifications projects back onto its pixel
    through the imported poses and the package's sonar / OpenCV conventions."""
    truth = bag(storage=storage, sonar=sonar, targets=True)
    ds = _read(truth.path)
    g = ds.acoustic.geometry
    hits = 0
    for f in ds.acoustic.frames:
        if f.image.max() == 0:
            continue  # the target is outside the fan at this time
        p = np.linalg.inv(f.pose) @ np.append(truth.sonar_target, 1.0)
        b = int(np.argmin(np.abs(g.beam_angles() - np.arctan2(p[1], p[0]))))
        k = int(np.argmin(np.abs(g.ranges() - np.linalg.norm(p[:3]))))
        assert np.unravel_index(np.argmax(f.image), f.image.shape) == (k, b)
        hits += 1
    assert hits >= 3
    import torch

    cam = ds.optical.camera
    hits = 0
    for f in ds.optical.frames:
        if f.image.max() == 0:
            continue
        p = (np.linalg.inv(f.pose) @ np.append(truth.camera_target, 1.0))[:3]
        uv, ok = cam.project(torch.tensor(p, dtype=torch.float64))
        assert bool(ok)
        u, v = (round(float(x)) for x in uv)
        assert f.image[v, u].tolist() == [255, 255, 255]
        hits += 1
    assert hits >= 2


@pytest.mark.parametrize("which", ["all", "sonar"])
def test_bag_without_message_definitions_uses_ours(tmp_path, which):
    """Old ROS 2 bags carry no definitions (``all``), some carry only the standard ones
    (``sonar``): the reader registers the standard and marine types they lack."""
    truth = write_bag(tmp_path, BagSpec(storage="sqlite3", sonar="projected", n_camera=2))
    db = next(truth.path.glob("*.db3"))
    con = sqlite3.connect(db)
    where = "" if which == "all" else " WHERE topic_type LIKE 'marine_acoustic_msgs/%'"
    assert con.execute("DELETE FROM message_definitions" + where).rowcount >= 1
    con.commit()
    con.close()
    _check_exact(_read(truth.path), truth)


def test_fisheye_distortion_and_body_camera_axes(bag):
    spec = dict(
        storage="mcap",
        sonar=None,
        distortion="equidistant",
        D=(0.1, -0.02, 0.003, -0.0004),
        camera_frame="camera_link",
    )
    truth = bag(**spec)
    ds = _read(truth.path, camera_axes="body")
    cam = ds.optical.camera
    assert isinstance(cam, FisheyeCamera)
    assert cam.k == (0.1, -0.02, 0.003, -0.0004)
    _check_exact(ds, truth, sonar=False)


def test_plumb_bob_distortion_is_undistorted(bag):
    import cv2

    D = (-0.2, 0.05, 0.001, -0.002, 0.0)
    truth = bag(storage="mcap", sonar=None, D=D, n_camera=2)
    ds = _read(truth.path)
    cam = ds.optical.camera
    assert isinstance(cam, PinholeCamera)
    expect = cv2.undistort(truth.camera_images[0], cam.K, np.array(D), None, cam.K)
    diff = np.abs(ds.optical.frames[0].image.astype(int) - expect.astype(int))
    assert np.median(diff) <= 1  # same mapping; remap and undistort round differently
    assert not np.array_equal(ds.optical.frames[0].image, truth.camera_images[0])
    model = ds.metadata["import"]["camera_model"]
    assert model["undistorted"] and model["distortion"] == list(D)
    raw = _read(truth.path, distortion="ignore")
    np.testing.assert_array_equal(raw.optical.frames[0].image, truth.camera_images[0])


def test_frames_outside_tf_span_are_skipped_and_counted(bag):
    truth = bag(storage="mcap", tf_t=(0.5, 1.5), camera=None)
    with pytest.warns(UserWarning, match=r"skipped 4 of 10 frame\(s\) \(4 outside the TF"):
        ds = read_recording(truth.path)
    t = ds.acoustic.timestamps() - 1_700_000_000
    assert t.min() >= 0.5 - 1e-6 and t.max() <= 1.5 + 1e-6
    assert ds.metadata["import"]["sonar"]["outside_tf"] == 4
    for f in ds.acoustic.frames:  # the kept ones are still exact
        k = int(np.argmin(np.abs(truth.sonar_t - f.timestamp)))
        np.testing.assert_allclose(f.pose, truth.sonar_poses[k], atol=1e-12)


def test_tf_dropout_longer_than_max_gap_is_not_interpolated(bag):
    truth = bag(storage="mcap", camera=None, tf_rate=2.0)
    with pytest.warns(UserWarning, match="outside the TF time span"):
        ds = read_recording(truth.path, sync={"max_tf_gap": 0.3})
    # TF at 0, 0.5, 1.0, ...: only sonar frames on a TF sample survive a 0.3 s limit
    assert len(ds.acoustic.frames) == 2
    ds = _read(truth.path)  # the default 1 s limit interpolates across 0.5 s
    assert len(ds.acoustic.frames) == 10


def test_non_monotonic_stamps_are_skipped(bag):
    truth = bag(storage="rosbag1", camera=None, shuffle_sonar_stamps=True)
    with pytest.warns(UserWarning, match="1 non-monotonic"):
        ds = read_recording(truth.path)
    assert len(ds.acoustic.frames) == 9
    assert np.all(np.diff(ds.acoustic.timestamps()) > 0)


def test_time_offset_moves_the_pose_lookup(bag):
    truth = bag(storage="mcap", sonar=None)
    ds = _read(truth.path, sync={"camera_offset": 0.05})
    f = ds.optical.frames[1]
    t_rel = f.timestamp - 1_700_000_000
    np.testing.assert_allclose(f.pose, wrist_pose(t_rel) @ T_WRIST_CAMERA, atol=1e-9)
    assert f.timestamp == pytest.approx(truth.camera_t[1] + 0.05)


def test_wrist_calibration_from_tf(bag):
    truth = bag(storage="mcap")
    ds = _read(truth.path, wrist_frame="wrist")
    from tests.io.test_ros_helpers import SONAR_AXES

    fix = np.eye(4)
    fix[:3, :3] = SONAR_AXES["projected"]
    np.testing.assert_allclose(ds.calibration.T_wrist_sonar, T_WRIST_SONAR @ fix, atol=1e-12)
    np.testing.assert_allclose(ds.calibration.T_wrist_camera, T_WRIST_CAMERA, atol=1e-12)
    # a moving "wrist" (here the world itself) is read at each sensor's first frame
    ds = _read(truth.path, wrist_frame="world")
    np.testing.assert_allclose(ds.calibration.T_wrist_sonar, ds.acoustic.frames[0].pose, atol=1e-12)
    np.testing.assert_allclose(ds.calibration.T_wrist_camera, ds.optical.frames[0].pose, atol=1e-12)


def test_missing_tf_is_an_error(bag):
    truth = bag(storage="mcap", with_tf=False)
    with pytest.raises(RecordingError, match="has no TF"):
        read_recording(truth.path)


def test_topic_selection_errors(bag):
    truth = bag(storage="mcap", extra_sonar_topic=True)
    with pytest.raises(RecordingError, match="several sonar topics"):
        read_recording(truth.path)
    ds = _read(truth.path, sonar_topic="/sonar/image")
    assert len(ds.acoustic.frames) == 10
    with pytest.raises(RecordingError, match="no topic '/nope'"):
        read_recording(truth.path, sonar_topic="/nope")
    with pytest.raises(RecordingError, match="not a sonar type"):
        read_recording(truth.path, sonar_topic="/tf")
    with pytest.raises(RecordingError, match="sensor frame 'ghost' is not in TF"):
        read_recording(truth.path, sonar_topic="/sonar/image", sonar_frame="ghost")
    with pytest.raises(ValueError):
        RosImportConfig(sonar_axes="sideways")


def test_images_without_camera_info(bag):
    truth = bag(storage="mcap", camera_info=False)
    with pytest.warns(UserWarning, match="importing the sonar only"):
        ds = read_recording(truth.path)
    assert ds.optical is None and len(ds.acoustic.frames) == 10
    with pytest.raises(RecordingError, match="no sensor_msgs/CameraInfo for camera topic"):
        read_recording(truth.path, camera_topic="/camera/image_raw")


def test_unknown_image_encoding(tmp_path):
    """A 16-bit camera image (a depth map, say) is refused with the encoding named."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from sonar_mast3r.io.ros.msgdefs import build_typestore

    store = build_typestore(2)
    path = tmp_path / "enc"
    T = store.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/cam/image_raw", "sensor_msgs/msg/Image", typestore=store)
        hdr = T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam"
        )
        msg = T["sensor_msgs/msg/Image"](
            header=hdr,
            height=2,
            width=2,
            encoding="16UC1",
            is_bigendian=0,
            step=4,
            data=np.zeros(8, np.uint8),
        )
        w.write(c, 1_000_000_000, bytes(store.serialize_cdr(msg, "sensor_msgs/msg/Image")))
        ci = w.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store)
        roi = T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        cinfo = T["sensor_msgs/msg/CameraInfo"](
            header=hdr,
            height=2,
            width=2,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=np.array([1.0, 0, 1, 0, 1, 1, 0, 0, 1]),
            r=np.eye(3).ravel(),
            p=np.zeros(12),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )
        w.write(ci, 1_000_000_000, bytes(store.serialize_cdr(cinfo, "sensor_msgs/msg/CameraInfo")))
        tc = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        tf = _tfmsg(store, False, [(1.0 - T0, "world", "cam", np.eye(4))])
        w.write(tc, 1_000_000_000, bytes(store.serialize_cdr(tf, "tf2_msgs/msg/TFMessage")))
    with pytest.raises(RecordingError, match="unsupported image encoding '16UC1'"):
        read_recording(path)


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap"])
def test_truncated_and_corrupt_recordings(tmp_path, storage):
    """Cut or damaged files give a RecordingError or a warning, never another exception."""
    spec = BagSpec(storage=storage, n_sonar=4, camera=None, tf_rate=5.0)
    truth = write_bag(tmp_path, spec)
    if storage == "rosbag1":
        f = truth.path
    else:
        f = next(truth.path.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
    data = f.read_bytes()
    outcomes = []
    for frac in (0.0, 0.5, 0.97):
        f.write_bytes(data[: int(len(data) * frac)])
        outcomes.append(_outcome(truth.path))
    bad = bytearray(data)
    for pos in np.random.default_rng(1).integers(0, len(bad), 30):
        bad[pos] ^= 0xFF
    f.write_bytes(bytes(bad))
    outcomes.append(_outcome(truth.path))
    assert outcomes[0] == "error"  # an empty file
    f.write_bytes(data)
    assert _outcome(truth.path) == "ok"


def _outcome(path) -> str:
    try:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            read_recording(path)
    except RecordingError:
        return "error"
    return "warned" if w else "ok"


def test_load_dataset_dispatches_to_ros(bag):
    from sonar_mast3r.errors import ConfigError
    from sonar_mast3r.io.loader import load_dataset

    truth = bag(storage="mcap")
    _check_exact(load_dataset(truth.path, progress=True), truth)
    ds = load_dataset(truth.path, max_frames=3)
    assert len(ds.acoustic.frames) == 3 and len(ds.optical.frames) == 3
    with pytest.raises(ConfigError, match="bogus"):
        load_dataset(truth.path, bogus=1)


def test_cli_import_writes_native(tmp_path, capsys):
    from sonar_mast3r.cli.main import main
    from sonar_mast3r.io.native import read_native

    truth = write_bag(tmp_path, BagSpec(storage="mcap"))
    out = tmp_path / "ds"
    with pytest.raises(SystemExit) as exc:
        main(["import", str(truth.path), "--out", str(out)])
    assert exc.value.code in (0, None)
    _check_exact(read_native(out), truth)
    with pytest.raises(SystemExit) as exc:  # an existing output is kept
        main(["import", str(truth.path), "--out", str(out)])
    assert exc.value.code == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["import", str(truth.path), "--list"])
    assert exc.value.code in (0, None)
    assert "auto-detected: sonar /sonar/image, camera /camera/image_raw" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # typed error -> exit 2, not a traceback
        main(["import", str(tmp_path / "missing.bag"), "--out", str(tmp_path / "x")])
    assert exc.value.code == 2


def test_cli_max_frames_on_ros_recordings(bag, tmp_path):
    """``info`` / ``convert`` / ``acoustic --max-frames`` select frames of a ROS recording too
    (they used to read all of them), and 0 frames is a clear error there."""
    import json

    from typer.testing import CliRunner

    from sonar_mast3r.cli.main import build_app
    from sonar_mast3r.errors import ConfigError
    from sonar_mast3r.io.loader import reader_options
    from sonar_mast3r.io.native import read_native

    truth = bag(storage="mcap")
    app = build_app()
    res = CliRunner().invoke(app, ["info", str(truth.path), "--json", "--max-frames", "2"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert s["acoustic"]["frames"] == 2 and s["optical"]["frames"] == 2
    out = tmp_path / "two"
    res = CliRunner().invoke(
        app, ["convert", str(truth.path), "--out", str(out), "--max-frames", "3"]
    )
    assert res.exit_code == 0, res.output
    small = read_native(out)
    assert len(small.acoustic.frames) == 3 and len(small.optical.frames) == 3
    # the first three of each sensor, exactly
    np.testing.assert_allclose(small.acoustic.timestamps(), truth.sonar_t[:3], atol=1e-9)
    np.testing.assert_allclose(small.optical.timestamps(), truth.camera_t[:3], atol=1e-9)
    np.testing.assert_array_equal(small.acoustic.frames[2].image, truth.sonar_images[2])
    res = CliRunner().invoke(app, ["info", str(truth.path), "--max-frames", "0"])
    assert isinstance(res.exception, ConfigError) and "--list" in str(res.exception)
    # the acoustic stage reads no camera frames, the depth renderer no sonar frames
    assert reader_options("ros", camera=False) == {"skip_camera": True}
    assert reader_options("ros", sonar=False) == {"skip_sonar": True}
    assert reader_options("oasis", sonar=False, camera=False) == {
        "load_camera": False,
        "max_frames": 1,
    }
    ds = read_recording(truth.path, **reader_options("ros", max_frames=4, camera=False))
    assert len(ds.acoustic.frames) == 4 and ds.optical is None
    with pytest.raises(ConfigError, match=">= 0"):
        reader_options("native", max_frames=-1)
