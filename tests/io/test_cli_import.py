"""``sonar-mast3r import`` options, checked on what they change in the written dataset.

Each test would fail if its option were ignored or wired to another field: the expected
values (timestamps, poses, intrinsics, which passes exist) differ from the defaults'.
"""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from sonar_mast3r.cli.main import build_app
from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io import oculus as oc
from sonar_mast3r.io.camera import PinholeCamera
from sonar_mast3r.io.native import read_native
from tests.io.test_oculus import _items
from tests.io.test_ros_helpers import (
    SONAR_AXES,
    T0,
    T_WRIST_CAMERA,
    T_WRIST_SONAR,
    wrist_pose,
)

SONAR_FIX = np.eye(4)
SONAR_FIX[:3, :3] = SONAR_AXES["projected"]


def _invoke(src, out, *args):
    return CliRunner().invoke(build_app(), ["import", str(src), "--out", str(out), *args])


def _import(src, out, *args):
    res = _invoke(src, out, *args)
    assert res.exit_code == 0, f"{res.output}\n{res.exception!r}"
    return read_native(out)


def _sonar_pose(t_rel: float) -> np.ndarray:
    return wrist_pose(t_rel) @ T_WRIST_SONAR @ SONAR_FIX


def _camera_pose(t_rel: float) -> np.ndarray:
    return wrist_pose(t_rel) @ T_WRIST_CAMERA


def test_stride_and_max_frames_keep_the_right_frames(bag, tmp_path):
    truth = bag(storage="mcap")
    ds = _import(truth.path, tmp_path / "s2", "--stride", "2")
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t[::2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t[::2], rtol=0, atol=1e-9)
    for f, k in zip(ds.acoustic.frames, range(0, 10, 2), strict=True):
        np.testing.assert_array_equal(f.image, truth.sonar_images[k])
        np.testing.assert_allclose(f.pose, truth.sonar_poses[k], atol=1e-9)
    for f, k in zip(ds.optical.frames, (0, 2), strict=True):
        np.testing.assert_array_equal(f.image, truth.camera_images[k])
        np.testing.assert_allclose(f.pose, truth.camera_poses[k], atol=1e-9)
    assert ds.metadata["import"]["sonar"]["stride_skipped"] == 5

    ds = _import(truth.path, tmp_path / "m3", "--max-frames", "3")
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t[:3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t[:3], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ds.acoustic.frames[2].image, truth.sonar_images[2])

    # max-frames counts after the stride: messages 0 and 3 of each sensor
    ds = _import(truth.path, tmp_path / "s3m2", "--stride", "3", "--max-frames", "2")
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t[[0, 3]], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t[[0, 3]], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ds.optical.frames[1].image, truth.camera_images[3])

    res = _invoke(truth.path, tmp_path / "s0", "--stride", "0")  # the parser refuses it
    assert res.exit_code == 2 and not (tmp_path / "s0").exists()


def test_no_sonar_and_no_camera(bag, tmp_path):
    truth = bag(storage="mcap")
    ds = _import(truth.path, tmp_path / "nc", "--no-camera")
    assert ds.optical is None and not (tmp_path / "nc" / "optical").exists()
    assert len(ds.acoustic.frames) == 10
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ds.acoustic.frames[-1].image, truth.sonar_images[-1])

    ds = _import(truth.path, tmp_path / "ns", "--no-sonar")
    assert ds.acoustic is None and not (tmp_path / "ns" / "acoustic").exists()
    assert len(ds.optical.frames) == 4
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ds.optical.frames[-1].image, truth.camera_images[-1])

    res = _invoke(truth.path, tmp_path / "none", "--no-sonar", "--no-camera")
    assert isinstance(res.exception, RecordingError) and "no sonar or camera" in str(res.exception)
    assert not (tmp_path / "none").exists()


@pytest.mark.parametrize(("sonar_dt", "camera_dt"), [(0.05, 0.0), (0.0, -0.04)])
def test_clock_offsets_shift_their_own_sensor_only(bag, tmp_path, sonar_dt, camera_dt):
    """--sonar-offset moves the sonar times and the sonar pose lookup, and nothing else
    (likewise --camera-offset)."""
    truth = bag(storage="mcap")
    out = tmp_path / "ds"
    args = ["--sonar-offset", str(sonar_dt), "--camera-offset", str(camera_dt)]
    ds = _import(truth.path, out, *args)
    assert len(ds.acoustic.frames) == 10 and len(ds.optical.frames) == 4
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t + sonar_dt, atol=1e-6)
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t + camera_dt, atol=1e-6)
    for f, t in zip(ds.acoustic.frames, truth.sonar_t - T0, strict=True):
        np.testing.assert_allclose(f.pose, _sonar_pose(t + sonar_dt), atol=1e-6)
    for f, t in zip(ds.optical.frames, truth.camera_t - T0, strict=True):
        np.testing.assert_allclose(f.pose, _camera_pose(t + camera_dt), atol=1e-6)


def test_receive_time_replaces_header_stamps(bag, tmp_path):
    """The bag received every sensor message 30 ms after its header stamp."""
    delay = 0.03
    truth = bag(storage="rosbag1", receive_delay=delay)
    ds = _import(truth.path, tmp_path / "hdr")  # default: header stamps
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ds.acoustic.frames[4].pose, truth.sonar_poses[4], atol=1e-9)

    ds = _import(truth.path, tmp_path / "rx", "--receive-time")
    assert len(ds.acoustic.frames) == 10 and len(ds.optical.frames) == 4
    np.testing.assert_allclose(ds.acoustic.timestamps(), truth.sonar_t + delay, atol=1e-6)
    np.testing.assert_allclose(ds.optical.timestamps(), truth.camera_t + delay, atol=1e-6)
    for f, t, img in zip(ds.acoustic.frames, truth.sonar_t - T0, truth.sonar_images, strict=True):
        np.testing.assert_array_equal(f.image, img)
        np.testing.assert_allclose(f.pose, _sonar_pose(t + delay), atol=1e-6)
    for f, t in zip(ds.optical.frames, truth.camera_t - T0, strict=True):
        np.testing.assert_allclose(f.pose, _camera_pose(t + delay), atol=1e-6)


def test_camera_info_topic_picks_the_calibration(bag, tmp_path):
    """The camera's sibling camera_info is a decoy (focal lengths doubled); the right one is
    on a topic only --camera-info-topic names."""
    truth = bag(
        storage="sqlite3",
        sonar=None,
        camera_info_topic="/calib/left",
        decoy_camera_info="/camera/camera_info",
    )
    fx, fy, cx, cy = truth.K
    ds = _import(truth.path, tmp_path / "auto")  # default: the sibling topic
    assert ds.optical.camera == PinholeCamera(64, 48, 2 * fx, 2 * fy, cx, cy)
    ds = _import(truth.path, tmp_path / "given", "--camera-info-topic", "/calib/left")
    assert ds.optical.camera == PinholeCamera(64, 48, fx, fy, cx, cy)
    assert len(ds.optical.frames) == 4
    np.testing.assert_array_equal(ds.optical.frames[0].image, truth.camera_images[0])
    res = _invoke(truth.path, tmp_path / "bad", "--camera-info-topic", "/nope")
    assert isinstance(res.exception, RecordingError) and "/nope" in str(res.exception)
    assert not (tmp_path / "bad").exists()


def test_oculus_stride_max_frames_and_identity_poses(tmp_path):
    items = _items(6)  # pings at 100.0, 100.1, ..., 100.5
    p = tmp_path / "a.oculus"
    oc.write_oculus_log_v1(p, items)
    images = [oc.parse_ping(m).image for _, m in items]
    ds = _import(p, tmp_path / "s2", "--identity-poses", "--stride", "2")
    np.testing.assert_allclose(ds.acoustic.timestamps(), [100.0, 100.2, 100.4], atol=1e-9)
    for f, k in zip(ds.acoustic.frames, (0, 2, 4), strict=True):
        np.testing.assert_array_equal(f.image, images[k])
        np.testing.assert_array_equal(f.pose, np.eye(4))
    assert "identity" in ds.metadata["import"]["poses"]
    ds = _import(p, tmp_path / "m2", "--identity-poses", "--stride", "2", "--max-frames", "2")
    np.testing.assert_allclose(ds.acoustic.timestamps(), [100.0, 100.2], atol=1e-9)
    ds = _import(p, tmp_path / "m4", "--identity-poses", "--max-frames", "4")
    np.testing.assert_allclose(ds.acoustic.timestamps(), [100.0, 100.1, 100.2, 100.3], atol=1e-9)
    np.testing.assert_array_equal(ds.acoustic.frames[3].image, images[3])


def test_oculus_trajectory_and_sonar_offset(tmp_path):
    items = _items(5)  # pings at 100.0 .. 100.4
    p = tmp_path / "a.oculus"
    oc.write_oculus_log_v1(p, items)
    traj = tmp_path / "traj.tum"
    s = np.sin(np.pi / 4)  # a constant 90 deg yaw, x = t - 99.9 m
    traj.write_text(f"99.9 0 1 2 0 0 {s} {s}\n100.9 1 1 2 0 0 {s} {s}\n")
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

    def expected(t):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [t - 99.9, 1.0, 2.0]
        return T

    t_log = 100.0 + 0.1 * np.arange(5)
    ds = _import(p, tmp_path / "traj", "--trajectory", str(traj))
    np.testing.assert_allclose(ds.acoustic.timestamps(), t_log, atol=1e-9)
    for f, t in zip(ds.acoustic.frames, t_log, strict=True):
        np.testing.assert_allclose(f.pose, expected(t), atol=1e-9)
    assert str(traj) in ds.metadata["import"]["poses"]

    ds = _import(p, tmp_path / "off", "--trajectory", str(traj), "--sonar-offset", "0.25")
    np.testing.assert_allclose(ds.acoustic.timestamps(), t_log + 0.25, atol=1e-9)
    for f, t in zip(ds.acoustic.frames, t_log + 0.25, strict=True):
        np.testing.assert_allclose(f.pose, expected(t), atol=1e-9)
    np.testing.assert_array_equal(ds.acoustic.frames[1].image, oc.parse_ping(items[1][1]).image)


def test_options_for_the_other_kind_of_source_are_refused(tmp_path):
    """ROS-only options on an Oculus log, Oculus-only ones on a bag, and --trajectory with
    --identity-poses fail before anything is read (they used to be ignored silently)."""
    from sonar_mast3r.errors import ConfigError

    log = tmp_path / "x.oculus"
    log.write_bytes(b"")  # never read: the options are checked first
    bag = tmp_path / "x.mcap"
    bag.write_bytes(b"")
    cases = [
        (log, ["--receive-time"], "--receive-time: ROS options"),
        (log, ["--camera-offset", "0.1", "--no-camera"], "--camera-offset, --no-camera"),
        (log, ["--sonar-topic", "/s"], "--sonar-topic"),
        (bag, ["--identity-poses"], "--identity-poses: options for Oculus"),
        (log, ["--identity-poses", "--trajectory", str(tmp_path / "t.tum")], "not both"),
    ]
    for src, extra, what in cases:
        res = CliRunner().invoke(
            build_app(), ["import", str(src), "--out", str(tmp_path / "o"), *extra]
        )
        assert isinstance(res.exception, ConfigError), (extra, res.output)
        assert what in str(res.exception)
        assert not (tmp_path / "o").exists()
