"""Image preparation against the reference loader's fixture cases, and the intrinsics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import PIL
import pytest
import torch

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.io.camera import PinholeCamera
from sonar_mast3r.models.mast3r import adjust_intrinsics, load_image, prepare_image
from sonar_mast3r.models.mast3r.preprocess import crop_box_16, resize_long_side

pytestmark = pytest.mark.usefixtures("one_thread")


def _cases(shared_dir: Path):
    root = shared_dir / "fixtures" / "mast3r_tiny"
    path = root / "preprocess_cases.json"
    if not path.is_file():
        pytest.skip("preprocessing fixture not available")
    return root, json.loads(path.read_text())


def test_preprocess_cases_match_reference(shared_dir):
    root, cases = _cases(shared_dir)
    assert len(cases) == 4
    # Bit-exact with Pillow 13 (the fixture's version); other versions may differ by 1 level.
    tol = 0 if PIL.__version__.split(".")[0] == "13" else 1
    for case in cases:
        raw = load_image(root / case["raw_file"])
        assert list(raw.shape[1::-1]) == case["raw_WxH"]
        expected = load_image(root / case["expected_file"])
        prep = prepare_image(raw)
        assert list(prep.resized_size) == case["resized_WxH"], case["name"]
        assert list(prep.true_shape) == case["true_shape_HW"], case["name"]
        assert prep.rgb.shape == expected.shape, case["name"]
        diff = np.abs(prep.rgb.astype(int) - expected.astype(int)).max()
        assert diff <= tol, (case["name"], diff)
        img = prep.img
        assert img.shape == (1, 3, *case["true_shape_HW"]) and img.dtype == torch.float32
        ref = (torch.from_numpy(expected).permute(2, 0, 1).float() / 255 - 0.5) / 0.5
        assert torch.allclose(img[0], ref, atol=tol / 127.5 + 1e-7)
        assert img.min() >= -1.0 and img.max() <= 1.0


@pytest.mark.parametrize(
    ("wh", "resized", "box"),
    [
        ((640, 480), (512, 384), (0, 0, 512, 384)),
        ((300, 210), (512, 358), (0, 3, 512, 355)),
        ((400, 600), (341, 512), (2, 0, 338, 512)),
        ((120, 120), (512, 512), (0, 64, 512, 448)),
        ((1920, 1080), (512, 288), (0, 0, 512, 288)),
        ((752, 480), (512, 327), (0, 3, 512, 323)),
    ],
)
def test_resize_and_crop_geometry(wh, resized, box):
    assert resize_long_side(wh) == resized
    assert crop_box_16(resized) == box


def test_float_input_is_truncated_like_mast3r_slam():
    rng = np.random.default_rng(0)
    f = rng.random((48, 64, 3))
    a = prepare_image(f)
    b = prepare_image((f * 255).astype(np.uint8))
    assert np.array_equal(a.rgb, b.rgb)


def test_intrinsics_follow_resize_and_crop():
    cam = PinholeCamera(400, 600, 300.0, 310.0, 199.5, 299.5)
    prep = prepare_image(np.zeros((600, 400, 3), np.uint8), camera=cam)
    out = prep.camera
    assert (out.width, out.height) == (336, 512)
    s = 341 / 400
    assert out.fx == pytest.approx(300 * s) and out.fy == pytest.approx(310 * 512 / 600)
    # Pixel-centre exact: the optical centre maps to the same scene ray after resize + crop.
    assert out.cx == pytest.approx((199.5 + 0.5) * s - 0.5 - 2)
    assert out.cy == pytest.approx((299.5 + 0.5) * 512 / 600 - 0.5)
    ref = adjust_intrinsics(cam, prep.resized_size, prep.crop_box, convention="reference")
    assert ref.cx == pytest.approx(199.5 * s - (341 - 336) / 2)
    assert abs(ref.cx - out.cx) < 0.5
    with pytest.raises(ConfigError, match="intrinsics"):
        prepare_image(np.zeros((100, 100, 3), np.uint8), camera=cam)


def test_bad_image_shape_rejected():
    with pytest.raises(ValueError, match="RGB"):
        prepare_image(np.zeros((4, 5, 6, 7), np.uint8))
    with pytest.raises(ConfigError, match="less than one 16-px patch"):
        prepare_image(np.zeros((20, 1000, 3), np.uint8))  # 512x10 after the resize
