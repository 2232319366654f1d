"""Fisheye rectification to the network pinhole camera, and output colour correction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.io import FisheyeCamera, PinholeCamera
from sonar_mast3r.optical import Rectifier, RectifyConfig, correct_colors


def test_fisheye_rectification_preserves_rays_and_depth() -> None:
    cam = FisheyeCamera(800, 600, 426.45, 426.45, 399.5, 299.5, (-0.03, 0.002, 0.0, 0.0))
    r = Rectifier(cam, RectifyConfig(width=512, height=384))
    pin = r.camera
    assert (pin.width, pin.height) == (512, 384)
    assert pin.fx == pin.fy and (pin.cx, pin.cy) == (255.5, 191.5)
    # every rectified pixel samples the fisheye pixel on the same ray
    rays = pin.rays(dtype=torch.float64)
    uv, ok = cam.project(rays)
    assert ok.all()
    assert np.abs(uv[..., 0].numpy() - r.map_x).max() < 1e-2
    assert np.abs(uv[..., 1].numpy() - r.map_y).max() < 1e-2
    # ray-length depth carries over (nearest neighbour), NaN stays NaN
    depth = np.full((600, 800), 2.0, np.float32)
    depth[:, :400] = np.nan
    d = r.depth(depth)
    assert d.shape == (384, 512)
    assert np.all(d[:, 300:] == 2.0) and np.all(np.isnan(d[:, :200]))
    img = np.zeros((600, 800, 3), np.uint8)
    img[:, 400:] = 200
    out = r.image(img)
    assert out.shape == (384, 512, 3) and out[:, 300:].min() == 200 and out[:, :200].max() == 0
    with pytest.raises(DatasetError, match="800x600"):
        r.image(np.zeros((100, 100, 3), np.uint8))


@pytest.mark.parametrize("size", [(1920, 1080), (1280, 1024), (1600, 1200)])
def test_fisheye_of_another_aspect_ratio_samples_only_the_image(size) -> None:
    """A 16:9 (or 5:4) fisheye into the 4:3 network image: balance 0 keeps only real pixels,
    balance 1 keeps all of the source and leaves what lies beyond it black."""
    W0, H0 = size
    cam = FisheyeCamera(
        W0, H0, 0.53 * W0, 0.53 * W0, (W0 - 1) / 2, (H0 - 1) / 2, (-0.03, 0.002, 0, 0)
    )
    inside = Rectifier(cam, RectifyConfig(balance=0.0))
    mx, my = inside.map_x, inside.map_y
    assert mx.min() >= -0.5 and my.min() >= -0.5 and mx.max() <= W0 - 0.5 and my.max() <= H0 - 0.5
    assert not inside._outside.any()
    whole = Rectifier(cam, RectifyConfig(balance=1.0))
    assert whole.camera.fx <= inside.camera.fx
    out = whole.image(np.full((H0, W0, 3), 200, np.uint8))
    assert np.all(out[whole._outside] == 0) and np.all(out[~whole._outside] == 200)


def test_pinhole_resize_adjusts_intrinsics() -> None:
    cam = PinholeCamera(1024, 768, 800.0, 800.0, 511.5, 383.5)
    r = Rectifier(cam, RectifyConfig(width=512, height=384))
    assert r.camera.fx == pytest.approx(400.0) and r.camera.cx == pytest.approx(255.5)
    # a point projects to corresponding pixels in the two images
    p = torch.tensor([[0.1, -0.05, 1.0]], dtype=torch.float64)
    uv0, _ = cam.project(p)
    uv1, _ = r.camera.project(p)
    assert torch.allclose((uv0 + 0.5) / 2 - 0.5, uv1)
    assert np.allclose(r.map_x[0, :3], [0.5, 2.5, 4.5])


def test_color_correction_equalizes_luma_only_on_outputs() -> None:
    g = np.random.default_rng(0)
    img = (100 + 20 * g.random((48, 64, 3))).astype(np.uint8)  # low contrast, hazy
    out = correct_colors(img)
    assert out.shape == img.shape and out.dtype == np.uint8
    lum = lambda x: x.astype(float) @ [0.299, 0.587, 0.114]  # noqa: E731
    assert lum(out).std() > 3 * lum(img).std()
    assert np.array_equal(correct_colors(img, "none"), img)
    assert correct_colors(img, "clahe").std() > img.std()
    with pytest.raises(ValueError, match="colour mode"):
        correct_colors(img, "bogus")
    with pytest.raises(ValueError, match="uint8 RGB"):
        correct_colors(img.astype(np.float32))
    with pytest.raises(ValueError, match="non-empty"):  # was a raw cv2.error
        correct_colors(img[:0])
