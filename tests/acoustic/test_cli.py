"""`sonar-mast3r acoustic` and `render-depth` on a slice of the tank recording."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from sonar_mast3r.cli.main import build_app
from sonar_mast3r.io.grid import OccupancyGrid


def run(*args: str):
    return CliRunner().invoke(build_app(), list(args))


@pytest.fixture(scope="module")
def carved(tmp_path_factory, oasis_tank):
    if not (oasis_tank / "son_poses.pkl").is_file():
        pytest.skip("tank recording not available")
    out = tmp_path_factory.mktemp("acoustic")
    res = run("acoustic", str(oasis_tank), "--out", str(out), "--max-frames", "60")
    assert res.exit_code == 0, res.output
    return out


def test_acoustic_outputs(carved):
    grid = OccupancyGrid.load(carved / "occupancy.npz")
    with np.load(carved / "occupancy.npz") as z:
        assert set(z.files) == {"occupied", "obs_count", "occ_count", "origin", "voxel_size"}
        assert z["occupied"].dtype == bool and z["obs_count"].shape == z["occupied"].shape
    assert grid.occupied.any()
    stats = json.loads((carved / "acoustic_stats.json").read_text())
    for key in (
        "frames_total",
        "frames_used",
        "carve_seconds",
        "frames_per_second",
        "voxel_size",
        "mode",
        "device",
    ):
        assert key in stats
    assert stats["mode"] == "exact" and stats["device"] == "cpu" and stats["frames_total"] == 60
    assert stats["voxel_size"] == 0.05
    assert (carved / "acoustic_mesh.ply").stat().st_size > 1000


def test_reference_mode_uses_published_grid(tmp_path, oasis_tank, carved):
    res = run(
        "acoustic",
        str(oasis_tank),
        "--out",
        str(tmp_path),
        "--mode",
        "reference",
        "--max-frames",
        "20",
        "--mesh-format",
        "glb",
    )
    assert res.exit_code == 0, res.output
    grid = OccupancyGrid.load(tmp_path)
    assert grid.shape == (48, 48, 26)
    np.testing.assert_allclose(grid.origin, [-0.5, -1.2, -0.5])
    assert (tmp_path / "acoustic_mesh.glb").is_file()


def test_render_depth_writes_16bit_and_colour(tmp_path, oasis_tank, carved):
    res = run(
        "render-depth",
        str(oasis_tank),
        "--acoustic",
        str(carved),
        "--out",
        str(tmp_path),
        "--scale",
        "0.05",
    )
    assert res.exit_code == 0, res.output
    png = Image.open(tmp_path / "depth_0000.png")
    assert png.mode in ("I;16", "I") and png.size == (80, 60)
    assert Image.open(tmp_path / "depth_0000_color.png").mode == "RGB"
    stats = json.loads((tmp_path / "depth_stats.json").read_text())
    assert len(stats["frames"]) == 4
    # the PNG holds the renderer's depth at that pose, in millimetres (0 = no surface)
    from sonar_mast3r.acoustic.render import DepthRenderer
    from sonar_mast3r.io.oasis import read_oasis

    optical = read_oasis(oasis_tank, max_frames=1).optical
    frame, cam = optical.frames[0], optical.camera.scaled(80, 60)
    want = DepthRenderer(OccupancyGrid.load(carved), cam).render(frame.pose, z_depth=False)
    want = want.cpu().numpy()
    got = np.asarray(png, dtype=np.float64)
    hit = np.isfinite(want)
    assert hit.mean() > 0.05 and stats["frames"][0]["valid_fraction"] == hit.mean()
    np.testing.assert_array_equal(got[~hit], 0)
    np.testing.assert_allclose(got[hit], np.round(want[hit] * 1000), atol=0.5)


def test_bad_input_exit_code_2(tmp_path, oasis_tank):
    from sonar_mast3r.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["acoustic", str(oasis_tank), "--out", str(tmp_path), "--mode", "fast"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(
            [
                "render-depth",
                str(oasis_tank),
                "--acoustic",
                str(tmp_path / "none"),
                "--out",
                str(tmp_path),
            ]
        )
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["acoustic", str(tmp_path / "missing"), "--out", str(tmp_path)])
    assert e.value.code == 2


def test_config_file_mode_is_kept_unless_overridden(tmp_path, oasis_tank, carved):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("mode: reference\nbatch_frames: 8\n")
    res = run(
        "acoustic",
        str(oasis_tank),
        "--out",
        str(tmp_path / "a"),
        "--config",
        str(cfg),
        "--max-frames",
        "5",
    )
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "a" / "acoustic_stats.json").read_text())["mode"] == "reference"
    res = run(
        "acoustic",
        str(oasis_tank),
        "--out",
        str(tmp_path / "b"),
        "--config",
        str(cfg),
        "--max-frames",
        "5",
        "--mode",
        "exact",
        "--voxel-size",
        "0.1",
    )
    assert res.exit_code == 0, res.output
    stats = json.loads((tmp_path / "b" / "acoustic_stats.json").read_text())
    assert stats["mode"] == "exact" and stats["voxel_size"] == 0.1


@pytest.mark.parametrize("bad", ["nan", "inf", "0", "2"])
def test_bad_voxel_size_fails_before_the_read(tmp_path, bad):
    from sonar_mast3r.errors import ConfigError

    # a dataset that does not exist: the option must be refused first
    res = run(
        "acoustic", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), "--voxel-size", bad
    )
    assert isinstance(res.exception, ConfigError) and "--voxel-size" in str(res.exception)


def test_render_depth_options_reach_the_renderer(tmp_path, oasis_tank, carved):
    """--z-depth, --subvoxel and --max-range give the renderer's output for those settings
    (and not the default one)."""
    from sonar_mast3r.acoustic.render import DepthRenderer
    from sonar_mast3r.io.oasis import read_oasis

    opts = ("--scale", "0.05", "--z-depth", "--subvoxel", "--max-range", "1.2")
    args = ("render-depth", str(oasis_tank), "--acoustic", str(carved), "--out", str(tmp_path))
    res = run(*args, *opts)
    assert res.exit_code == 0, res.output
    stats = json.loads((tmp_path / "depth_stats.json").read_text())
    assert stats["z_depth"] is True and stats["subvoxel"] is True
    got = np.asarray(Image.open(tmp_path / "depth_0000.png"), dtype=np.float64)
    optical = read_oasis(oasis_tank, max_frames=1).optical
    frame, cam = optical.frames[0], optical.camera.scaled(80, 60)
    r = DepthRenderer(OccupancyGrid.load(carved), cam)
    want = r.render(frame.pose, z_depth=True, subvoxel=True, max_range=1.2).cpu().numpy()
    plain = r.render(frame.pose).cpu().numpy()
    hit = np.isfinite(want)
    assert hit.any() and (np.isfinite(plain) & (plain > 1.25) & ~hit).any()  # cut by range
    np.testing.assert_array_equal(got[~hit], 0)
    np.testing.assert_allclose(got[hit], np.round(want[hit] * 1000), atol=0.5)
    both = hit & np.isfinite(plain)
    assert np.abs(want[both] - plain[both]).max() > 0.005  # the options changed the depths
