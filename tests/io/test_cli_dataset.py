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
