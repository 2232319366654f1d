"""Bad input built in Python (not read from a file) is refused where it enters the API, with a
typed error, instead of crashing deep inside or giving wrong numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sonar_mast3r.acoustic.render import DepthRenderer, render_depth
from sonar_mast3r.errors import DatasetError, PoseError
from sonar_mast3r.eval.objects import size_table
from sonar_mast3r.io import (
    FisheyeCamera,
    ObjectTruth,
    OccupancyGrid,
    PinholeCamera,
    SonarGeometry,
)
from sonar_mast3r.optical.rectify import Rectifier, RectifyConfig

CAM = PinholeCamera(16, 12, 12.0, 12.0, 7.5, 5.5)


def _grid() -> OccupancyGrid:
    occ = np.zeros((10, 10, 10), bool)
    occ[:, :, 1] = True
    return OccupancyGrid(occ, np.array([-0.5, -0.5, -0.1]), 0.1)


def _down() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 0.5]
    return T


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fx": 0.0}, "fx must be a positive"),
        ({"fy": -12.0}, "fy must be a positive"),
        ({"cx": math.nan}, "cx must be finite"),
        ({"width": 0}, "width must be a positive integer"),
        ({"height": 12.5}, "height must be a positive integer"),
    ],
)
def test_camera_intrinsics_are_checked_when_built(kwargs, match) -> None:
    args = {"width": 16, "height": 12, "fx": 12.0, "fy": 12.0, "cx": 7.5, "cy": 5.5} | kwargs
    with pytest.raises(DatasetError, match=match):
        PinholeCamera(**args)
    with pytest.raises(DatasetError, match=match):
        FisheyeCamera(**args)


def test_camera_sizes_and_distortion() -> None:
    assert PinholeCamera(16.0, 12.0, 12.0, 12.0, 7.5, 5.5).width == 16  # whole floats are fine
    assert isinstance(PinholeCamera(np.int64(16), 12, 12.0, 12.0, 7.5, 5.5).width, int)
    with pytest.raises(DatasetError, match="k must be 4 finite"):
        FisheyeCamera(16, 12, 12.0, 12.0, 7.5, 5.5, (0.0, 0.0, 0.0))
    with pytest.raises(DatasetError, match="k must be 4 finite"):
        FisheyeCamera(16, 12, 12.0, 12.0, 7.5, 5.5, (math.nan, 0.0, 0.0, 0.0))
    with pytest.raises(DatasetError, match="width"):
        CAM.scaled(0, 12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"min_range": 3.0}, "min_range < max_range"),
        ({"max_range": 0.0}, "min_range < max_range"),
        ({"azimuth_fov": 130.0}, r"azimuth_fov .* \(degrees\?\)"),
        ({"elevation_aperture": 0.0}, "elevation_aperture"),
        ({"n_beams": 0}, "n_beams"),
        ({"layout": "Polar"}, "layout"),
        ({"cartesian_width": 0}, "cartesian_width"),
        ({"beam_angles_table": np.linspace(1.0, -1.0, 512)}, "beam_angles_table"),
        ({"ranges_table": np.linspace(0.1, 2.0, 10)}, "ranges_table"),
    ],
)
def test_sonar_geometry_is_checked_when_built(kwargs, match) -> None:
    with pytest.raises(DatasetError, match=match):
        SonarGeometry(**kwargs)


def test_default_and_explicit_table_geometries_still_build() -> None:
    g = SonarGeometry(beam_angles_table=SonarGeometry().beam_angles(), layout="cartesian")
    assert g.image_shape() == (398, 722)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.zeros((4, 4), bool), np.zeros(3), 0.1), "expected \\(X, Y, Z\\)"),
        ((np.zeros((4, 4, 4), bool), np.zeros(3), 0.0), "voxel_size"),
        ((np.zeros((4, 4, 4), bool), np.zeros(3), -0.1), "voxel_size"),
        ((np.zeros((4, 4, 4), bool), np.array([np.nan, 0, 0]), 0.1), "origin"),
        ((np.zeros((4, 4, 4), bool), np.zeros(2), 0.1), "origin"),
        ((np.zeros((4, 4, 4), bool), np.zeros(3), 0.1, np.zeros((4, 4, 3))), "obs_count"),
    ],
)
def test_occupancy_grid_is_checked_when_built(args, match) -> None:
    with pytest.raises(DatasetError, match=match):
        OccupancyGrid(*args)


def test_render_refuses_poses_that_are_not_rigid() -> None:
    grid, T = _grid(), _down()
    ok = render_depth(grid, CAM, T)
    assert torch.isfinite(ok).all()
    scaled = T.copy()
    scaled[:3, :3] *= 2.0  # rays of length 2: every depth would be half the truth
    with pytest.raises(PoseError, match="not orthonormal"):
        render_depth(grid, CAM, scaled)
    with pytest.raises(PoseError, match=r"\(4, 4\) or \(P, 4, 4\), got \(3, 4\)"):
        render_depth(grid, CAM, T[:3])
    batch = np.stack([T, T, scaled])
    with pytest.raises(PoseError, match="camera pose 2"):
        DepthRenderer(grid, CAM).render(batch)
    mirrored = T.copy()
    mirrored[:3, 0] *= -1
    with pytest.raises(PoseError, match="reflection"):
        render_depth(grid, CAM, mirrored)
    bad_row = T.copy()
    bad_row[3, 3] = 2.0
    with pytest.raises(PoseError, match="last row"):
        render_depth(grid, CAM, torch.as_tensor(bad_row))


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((12, 16), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((12, 16, 4), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((3, 12, 16), np.uint8), r"\(H, W, 3\)"),
        (np.full((12, 16, 3), 0.5, np.float32), "dtype float32, expected uint8"),
        (np.full((12, 16, 3), 128.0), "dtype float64, expected uint8"),
        (np.full((12, 16, 3), 30000, np.uint16), "dtype uint16"),
        (torch.zeros(12, 16, 3, dtype=torch.uint8), "numpy array"),
    ],
)
def test_rectifier_refuses_images_it_would_mangle(image, match) -> None:
    rect = Rectifier(CAM, RectifyConfig(width=16, height=16))
    with pytest.raises(DatasetError, match=match):
        rect.image(image)


def test_rectifier_refuses_depth_of_another_size() -> None:
    rect = Rectifier(CAM, RectifyConfig(width=16, height=16))
    assert rect.depth(np.ones((12, 16), np.float32)).shape == (16, 16)
    with pytest.raises(DatasetError, match=r"depth has shape \(16, 12\)"):
        rect.depth(np.ones((16, 12), np.float32))


def _box(**kw) -> ObjectTruth:
    args = {
        "name": "box",
        "size": 0.2,
        "size_definition": "obb_max_extent",
        "center": np.array([0.0, 0.0, 0.06]),
        "rotation": np.eye(3),
        "extents": np.array([0.2, 0.1, 0.1]),
    } | kw
    return ObjectTruth(**args)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"rotation": 2.0 * np.eye(3)}, PoseError, "not orthonormal"),
        ({"rotation": np.eye(4)}, DatasetError, "expected 3x3"),
        ({"size": 0.0}, DatasetError, "size must be positive"),
        ({"extents": -np.ones(3)}, DatasetError, "extents"),
        ({"size_definition": "max_extent"}, DatasetError, "size_definition"),
        ({"size_axis": 3}, DatasetError, "size_axis"),
    ],
)
def test_size_table_refuses_objects_it_cannot_measure(kwargs, error, match) -> None:
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (2000, 3)) * [2, 1, 1] + [0, 0, 0.06]
    assert size_table(pts, [_box()]).rows[0].measured == pytest.approx(0.2, abs=0.01)
    with pytest.raises(error, match=match):
        size_table(pts, [_box(**kwargs)])


def test_backends_refuse_byte_images() -> None:
    from sonar_mast3r.models.stereo import StereoConfig

    model = StereoConfig().setup(device="cpu")
    with pytest.raises(ValueError, match=r"float images in \[-1, 1\], got torch.uint8"):
        model.encode(torch.zeros(1, 3, 16, 16, dtype=torch.uint8))


def test_pipeline_step_refuses_a_gray_image() -> None:
    from sonar_mast3r.io import CameraFrame
    from tests.doubles import synthetic_dataset
    from tests.fusion.helpers import build

    ds = synthetic_dataset(2, path_length=0.1)
    pipe, _ = build(ds)
    f = ds.optical.frames[0]
    with pytest.raises(DatasetError, match=r"\(H, W, 3\)"):
        pipe.step(CameraFrame(f.image[..., 0], f.timestamp, f.pose, f.index))
    assert pipe.step(f).mode == "keyframe"  # nothing lost: the next good frame goes on
