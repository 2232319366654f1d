"""``sonar-mast3r info`` / ``validate`` on native and OASIS datasets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from sonar_mast3r.cli.dataset import register
from sonar_mast3r.errors import DatasetError
from sonar_mast3r.io.native import read_native, write_native
from sonar_mast3r.io.oasis import read_oasis
from tests.io.test_native import assert_same, make_dataset


@pytest.fixture
def app() -> typer.Typer:
    a = typer.Typer()
    register(a)
    return a


def test_info_json_and_table(tmp_path, app):
    root = write_native(make_dataset(tmp_path), tmp_path / "native")
    res = CliRunner().invoke(app, ["info", str(root), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert s["layout"] == "native" and s["acoustic"]["frames"] == 4
    assert s["optical"]["camera"]["model"] == "fisheye" and s["optical"]["depth_frames"] == 2
    assert [o["name"] for o in s["ground_truth"]["objects"]] == ["crate", "stick"]
    assert s["metadata"]["ntu"] == 12.39
    res = CliRunner().invoke(app, ["info", str(root)])
    assert res.exit_code == 0 and "fisheye" in res.output and "crate" in res.output


def test_validate(tmp_path, app):
    ds = make_dataset(tmp_path)
    ds.ground_truth.scene_mesh_path.write_text("not a mesh at all")
    root = write_native(ds, tmp_path / "native")
    res = CliRunner().invoke(app, ["validate", str(root), "--no-meshes"])
    assert res.exit_code == 0 and "valid" in res.output
    ds.acoustic.frames[1].image[:] = 0
    root2 = write_native(ds, tmp_path / "n2")
    res = CliRunner().invoke(app, ["validate", str(root2), "--strict", "--no-meshes"])
    assert res.exit_code == 1 and "all-black" in res.output
    (root / "acoustic" / "frames" / "000003.npz").unlink()
    res = CliRunner().invoke(app, ["validate", str(root)])
    assert isinstance(res.exception, DatasetError) and "000003.npz" in str(res.exception)


def test_tank_to_native_round_trip(oasis_tank, tmp_path, app):
    ds = read_oasis(oasis_tank, frames=[0, 600, 1222], load_camera=False)
    root = write_native(ds, tmp_path / "tank")
    back = read_native(root)
    assert_same(ds, back)
    assert back.metadata["oasis"]["voxel_size"] == 2.0 / 398 * 10
    geometry = back.acoustic.geometry
    assert not geometry.cartesian_mirrored and geometry.layout == "cartesian"
    assert [f.index for f in back.acoustic.frames] == [0, 600, 1222]
    res = CliRunner().invoke(app, ["info", str(oasis_tank), "--json", "--max-frames", "2"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert s["layout"] == "oasis" and s["acoustic"]["frames"] == 2
    assert s["metadata"]["sonar_frames_total"] == 1223
    np.testing.assert_allclose(s["optical"]["camera"]["size"], [1600, 1200])


def test_convert_native_subset(tmp_path, app):
    root = write_native(make_dataset(tmp_path), tmp_path / "native")
    out = tmp_path / "small"
    res = CliRunner().invoke(app, ["convert", str(root), "--out", str(out), "--max-frames", "2"])
    assert res.exit_code == 0, res.output
    small = read_native(out)
    assert len(small.acoustic.frames) == 2 and small.metadata["ntu"] == 12.39
    res = CliRunner().invoke(app, ["convert", str(root), "--out", str(out)])
    assert isinstance(res.exception, DatasetError) and "already exists" in str(res.exception)


def _smooth_rgb(h: int, w: int, k: int) -> np.ndarray:
    """A smooth picture (JPEG keeps it close): gradients that differ per frame."""
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([40 + 8 * x + 10 * k, 60 + 9 * y, np.full_like(x, 120 + 20 * k)], axis=-1)
    return rgb.clip(0, 255).astype(np.uint8)


def test_convert_jpg_writes_jpeg_images_close_to_the_originals(tmp_path, app):
    ds = make_dataset(tmp_path)
    for k, f in enumerate(ds.optical.frames):
        f.image = _smooth_rgb(*f.image.shape[:2], k)
    root = write_native(ds, tmp_path / "native")
    res = CliRunner().invoke(app, ["convert", str(root), "--out", str(tmp_path / "j"), "--jpg"])
    assert res.exit_code == 0, res.output
    images = sorted(p.name for p in (tmp_path / "j" / "optical" / "images").iterdir())
    assert images == ["000000.jpg", "000001.jpg", "000002.jpg"]
    meta = json.loads((tmp_path / "j" / "meta.json").read_text(encoding="utf-8"))
    assert meta["optical"]["image_format"] == "jpg"
    back = read_native(tmp_path / "j")
    for f, orig in zip(back.optical.frames, ds.optical.frames, strict=True):
        assert f.image.shape == orig.image.shape and f.image.dtype == np.uint8
        err = np.abs(f.image.astype(int) - orig.image.astype(int))
        assert err.mean() < 3 and err.max() < 30
    # lossy for the camera only: the sonar frames and poses stay exact
    for f, orig in zip(back.acoustic.frames, ds.acoustic.frames, strict=True):
        np.testing.assert_array_equal(f.image, orig.image)
        np.testing.assert_array_equal(f.pose, orig.pose)
    # without --jpg: lossless PNG, the same pixels
    res = CliRunner().invoke(app, ["convert", str(root), "--out", str(tmp_path / "p")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "p" / "optical" / "images" / "000000.png").is_file()
    png = read_native(tmp_path / "p")
    np.testing.assert_array_equal(png.optical.frames[2].image, ds.optical.frames[2].image)


def test_validate_meshes_option(tmp_path, app):
    """--meshes (the default) parses the ground-truth meshes and warns about a broken one;
    --no-meshes does not read them."""
    ds = make_dataset(tmp_path)
    ds.ground_truth.scene_mesh_path.write_text("not a mesh at all")
    root = write_native(ds, tmp_path / "native")
    for args in ([], ["--meshes"]):
        res = CliRunner().invoke(app, ["validate", str(root), *args])
        assert res.exit_code == 0, res.output
        text = " ".join(res.output.split())
        assert "warning" in text and "ground-truth mesh 'scene'" in text and "valid" in text
    res = CliRunner().invoke(app, ["validate", str(root), "--strict", "--meshes"])
    assert res.exit_code == 1 and "ground-truth mesh" in " ".join(res.output.split())
    res = CliRunner().invoke(app, ["validate", str(root), "--strict", "--no-meshes"])
    assert res.exit_code == 0, res.output
    assert "warning" not in res.output and "mesh" not in res.output
