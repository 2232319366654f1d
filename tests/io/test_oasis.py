"""OASIS folder reader: synthetic folders (conventions, bad input) and the real tank recording."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sonar_mast3r.errors import ConfigError, DatasetError, PoseError, UnsafePickleError
from sonar_mast3r.io import load_dataset
from sonar_mast3r.io.oasis import R_OASIS_CAMERA, read_oasis

SIDECAR = """
sonar: {n_ranges: 20, cartesian_width: 30}
camera: {width: 16, height: 12, fx: 10.0, fy: 10.0, cx: 7.5, cy: 5.5}
frame_rate_hz: 5
"""


def _pose(yaw: float, t=(0.0, 0.0, 0.0)) -> list[list[float]]:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T.tolist()


def _make_folder(root: Path, n_sonar: int = 5, n_cam: int = 2, sidecar: str = SIDECAR) -> Path:
    rng = np.random.default_rng(0)
    (root / "sonar").mkdir(parents=True)
    (root / "color").mkdir()
    for i in range(n_sonar):
        Image.fromarray(rng.integers(0, 255, (20, 30), dtype=np.uint8)).save(
            root / "sonar" / f"image_{i:04d}.png"
        )
    for i in range(n_cam):
        Image.fromarray(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)).save(
            root / "color" / f"image_{i:04d}.png"
        )
    (root / "son_poses.pkl").write_bytes(
        pickle.dumps([_pose(0.1 * i, (i, 0, 0)) for i in range(n_sonar)], protocol=4)
    )
    (root / "cam_poses.pkl").write_bytes(
        pickle.dumps([_pose(0.2 * i) for i in range(n_cam)], protocol=4)
    )
    if sidecar:
        (root / "oasis.yaml").write_text(sidecar)
    return root


def test_synthetic_folder_conventions(tmp_path):
    root = _make_folder(tmp_path / "scene")
    ds = load_dataset(root)
    assert ds.name == "scene"
    ac = ds.acoustic
    assert ac.geometry.layout == "cartesian" and not ac.geometry.cartesian_mirrored
    assert len(ac.frames) == 5
    stored = np.asarray(Image.open(root / "sonar" / "image_0003.png"))
    np.testing.assert_array_equal(ac.frames[3].image, stored)  # as stored: not un-mirrored
    assert ac.frames[3].image.dtype == np.uint8
    np.testing.assert_allclose(ac.timestamps(), np.arange(5) / 5.0)
    np.testing.assert_allclose(ac.frames[2].pose, _pose(0.2, (2, 0, 0)))
    # camera: T_WC' = T_WC inv(R); with identity stored pose, image +u = stored -y, +v = +x
    cam0 = ds.optical.frames[0].pose
    np.testing.assert_allclose(cam0, R_OASIS_CAMERA.T, atol=1e-12)
    np.testing.assert_allclose(cam0[:3, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(cam0[:3, 1], [1, 0, 0], atol=1e-12)
    assert ds.optical.camera.width == 16 and ds.optical.frames[1].image.shape == (12, 16, 3)
    assert ds.metadata["frame_rate_hz"] == 5
    assert "synthesized" in ds.metadata["timestamps"]
    assert ds.metadata["oasis"]["voxel_size"] == pytest.approx(2.0 / 20 * 10)


def test_rgb_sonar_png_is_reduced_like_the_reference(tmp_path):
    root = _make_folder(tmp_path / "s", n_sonar=2)
    rgb = np.random.default_rng(1).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(root / "sonar" / "image_0001.png")
    ds = read_oasis(root)
    expected = np.asarray(Image.fromarray(rgb).convert("L"))
    np.testing.assert_array_equal(ds.acoustic.frames[1].image, expected)


def test_frame_selection(tmp_path):
    root = _make_folder(tmp_path / "s", n_sonar=6)
    ds = read_oasis(root, frames=slice(1, None, 2), max_frames=2, load_camera=False)
    assert [f.index for f in ds.acoustic.frames] == [1, 3]
    assert ds.optical is None
    np.testing.assert_allclose(ds.acoustic.timestamps(), [0.2, 0.6])
    assert [f.index for f in read_oasis(root, frames=[0, 5]).acoustic.frames] == [0, 5]
    with pytest.raises(ConfigError):
        read_oasis(root, frames=[3, 1])
    with pytest.raises(ConfigError):
        read_oasis(root, frames=[9])


def test_count_mismatch_names_both_files(tmp_path):
    root = _make_folder(tmp_path / "s")
    (root / "sonar" / "image_0004.png").unlink()
    with pytest.raises(DatasetError) as err:
        read_oasis(root)
    msg = str(err.value)
    assert "4 sonar images" in msg and "5 poses" in msg and "son_poses.pkl" in msg


def test_bad_poses_and_images(tmp_path):
    root = _make_folder(tmp_path / "a")
    poses = [_pose(0.0) for _ in range(5)]
    poses[2][0][3] = float("nan")
    (root / "son_poses.pkl").write_bytes(pickle.dumps(poses))
    with pytest.raises(PoseError, match="pose 2"):
        read_oasis(root)

    root = _make_folder(tmp_path / "b")
    poses = [_pose(0.0) for _ in range(5)]
    poses[1][0][0] = 2.0
    (root / "son_poses.pkl").write_bytes(pickle.dumps(poses))
    with pytest.raises(PoseError, match="orthonormal"):
        read_oasis(root)

    root = _make_folder(tmp_path / "c")
    (root / "cam_poses.pkl").write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(UnsafePickleError):
        read_oasis(root)

    root = _make_folder(tmp_path / "d")
    Image.fromarray(np.zeros((21, 30), np.uint8)).save(root / "sonar" / "image_0002.png")
    with pytest.raises(DatasetError, match=r"image_0002\.png"):
        read_oasis(root)

    root = _make_folder(tmp_path / "e")
    (root / "sonar" / "image_0001.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(DatasetError, match=r"image_0001\.png"):
        read_oasis(root)


def test_sidecar_validation(tmp_path):
    root = _make_folder(tmp_path / "s", sidecar=SIDECAR + "reconstruction: {voxel_sise: 0.1}\n")
    with pytest.raises(ConfigError, match="voxel_sise"):
        read_oasis(root)
    (root / "oasis.yaml").write_text(SIDECAR + "reconstruction: {min_pose_delta: -1}\n")
    with pytest.raises(ConfigError, match="min_pose_delta"):
        read_oasis(root)
    (root / "oasis.yaml").write_text("sonar: [unclosed")
    with pytest.raises(ConfigError, match="YAML"):
        read_oasis(root)
    other = tmp_path / "explicit.yaml"
    other.write_text(SIDECAR + "reconstruction: {grid_origin: [0, 0, 0], sonar_downsample: 4}\n")
    ds = read_oasis(root, sidecar=other)
    assert ds.metadata["oasis"]["grid_origin"] == [0.0, 0.0, 0.0]
    assert ds.metadata["oasis"]["voxel_size"] == pytest.approx(2.0 / 20 * 4)
    with pytest.raises(ConfigError, match="not found"):
        read_oasis(root, sidecar=tmp_path / "nope.yaml")


def test_unknown_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        load_dataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "missing")


# --- the real tank recording -----------------------------------------------------------------


def test_tank_first_frames_and_conventions(oasis_tank):
    ds = read_oasis(oasis_tank, max_frames=3)
    g = ds.acoustic.geometry
    assert (g.n_ranges, g.n_beams, g.cartesian_width) == (398, 512, 722)
    assert g.layout == "cartesian" and not g.cartesian_mirrored
    assert np.degrees(g.azimuth_fov) == pytest.approx(130) and g.max_range == 2.0
    img = ds.acoustic.frames[0].image
    assert img.shape == (398, 722) and img.dtype == np.uint8 and img.max() > 0
    assert ds.metadata["oasis"] == {
        "grid_origin": [-0.5, -1.2, -0.5],
        "grid_size": [2.4, 2.4, 1.3],
        "sonar_downsample": 10,
        "voxel_size": 2.0 / 398 * 10,
        "range_window": 20,
        "empty_ranges": 10,
        "occupancy_threshold": 1,
        "false_negative_rate": 0.5,
        "min_pose_delta": 0.01,
    }
    # sonar boresight points downward in every frame (README)
    for f in ds.acoustic.frames:
        assert f.pose[2, 0] < -0.3
    cam = ds.optical.camera
    assert (cam.width, cam.height) == (1600, 1200) and cam.fx == pytest.approx(1156.98, abs=0.01)
    frames = ds.optical.frames
    assert len(frames) == 4 and frames[0].image.shape == (1200, 1600, 3)
    down = [np.degrees(np.arcsin(-f.pose[2, 2])) for f in frames]  # optical axis below horizon
    assert down[0] == pytest.approx(64, abs=2)
    assert all(d == pytest.approx(17, abs=3) for d in down[1:])
    for f in frames:
        assert abs(f.pose[2, 0]) < 0.05  # image rows horizontal: no roll
        assert f.pose[2, 1] < 0  # image +v (down the rows) points down in the world
        assert 0.3 < f.pose[2, 3] < 0.6  # centres in the wrist workspace


def test_tank_full_load(oasis_tank):
    ds = load_dataset(oasis_tank, load_camera=False)
    frames = ds.acoustic.frames
    assert len(frames) == 1223 and ds.metadata["sonar_frames_total"] == 1223
    assert [f.index for f in frames[:3]] == [0, 1, 2] and frames[-1].index == 1222
    assert all(f.image.shape == (398, 722) for f in frames)
    pos = ds.acoustic.poses()[:, :3, 3]
    horiz = np.hypot(pos[:, 0], pos[:, 1])
    assert horiz.min() > 0.4 and horiz.max() < 0.62
    assert pos[:, 2].min() > 0.45 and pos[:, 2].max() < 0.62
    assert np.all(np.diff(ds.acoustic.timestamps()) > 0)
