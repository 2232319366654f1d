"""Camera models and pose helpers: round trips and OpenCV agreement."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from sonar_mast3r.errors import PoseError
from sonar_mast3r.io import FisheyeCamera, PinholeCamera
from sonar_mast3r.io.poses import invert_pose, validate_pose, validate_timestamps


def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([ax, ay, az], dtype=np.float64))[0]


def test_pinhole_round_trip():
    cam = PinholeCamera(64, 48, 50.0, 52.0, 31.5, 23.5)
    rays = cam.rays(dtype=torch.float64)
    assert rays.shape == (48, 64, 3)
    assert torch.allclose(rays.norm(dim=-1), torch.ones(48, 64, dtype=torch.float64))
    uv, ok = cam.project(rays * 2.0)
    assert ok.all()
    assert torch.allclose(uv, cam.pixel_grid(dtype=torch.float64), atol=1e-9)


def test_fisheye_matches_opencv_and_round_trips():
    cam = FisheyeCamera(160, 120, 60.0, 60.0, 79.5, 59.5, (0.05, -0.01, 0.002, -0.0005))
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -1, 0.2], [1, 1, 2], size=(200, 3))
    ours, _ = cam.project(torch.from_numpy(pts))
    ref, _ = cv2.fisheye.projectPoints(pts[None], np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(ours.numpy(), ref[0], atol=1e-6)
    rays = cam.rays(dtype=torch.float64)
    uv, ok = cam.project(rays)
    assert ok.all()
    assert torch.allclose(uv, cam.pixel_grid(dtype=torch.float64), atol=1e-6)


def test_scaled_keeps_pixel_centres():
    cam = PinholeCamera(1600, 1200, 1000.0, 1000.0, 799.5, 599.5)
    s = cam.scaled(512, 384)
    assert s.cx == pytest.approx(255.5) and s.cy == pytest.approx(191.5)
    assert s.fx == pytest.approx(320.0)


def test_validate_pose_rejects_bad_input():
    T = np.eye(4)
    T[:3, :3] = _rot(0.1, 0.2, 0.3)
    assert validate_pose(T).dtype == np.float64
    for bad in (np.eye(3), np.full((4, 4), np.nan), np.diag([1.0, 1.0, -1.0, 1.0]), 2 * np.eye(4)):
        with pytest.raises(PoseError):
            validate_pose(bad, "poses.txt", "pose 3")
    Ti = invert_pose(T)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-12)


def test_timestamps_must_increase():
    validate_timestamps([0.0, 0.1, 0.2])
    with pytest.raises(PoseError, match="not strictly increasing"):
        validate_timestamps([0.0, 0.2, 0.1])
