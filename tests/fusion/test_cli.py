"""`sonar-mast3r run` end to end; the offline CLI and the streaming API give the same map."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

import sonar_mast3r.cli.run as run_cli
from sonar_mast3r.cli.main import build_app
from sonar_mast3r.errors import ConfigError
from sonar_mast3r.fusion import sim3
from sonar_mast3r.fusion.config import load_fusion_config
from sonar_mast3r.fusion.outputs import OUTPUT_FILES, read_ply_points
from sonar_mast3r.fusion.pipeline import GridDepth
from sonar_mast3r.fusion.visibility import depth_edges
from sonar_mast3r.io import load_dataset
from sonar_mast3r.io.native import write_native
from tests.doubles import (
    GroundTruthPointmapDouble,
    analytic_grid,
    register_dataset,
    synthetic_dataset,
)
from tests.fusion.helpers import SMALL


@pytest.fixture(scope="module")
def on_disk(tmp_path_factory):
    root = tmp_path_factory.mktemp("fusion_cli")
    ds_path = write_native(synthetic_dataset(16, path_length=0.8), root / "ds")
    grid_dir = root / "acoustic"
    grid_dir.mkdir()
    analytic_grid().save(grid_dir / "occupancy.npz")
    cfg_path = root / "fusion_small.yaml"
    cfg_path.write_text(
        yaml.safe_dump(
            {"inherit": str(run_cli.__file__).replace("cli/run.py", "configs/fusion.yaml"), **SMALL}
        )
    )
    return ds_path, grid_dir, cfg_path


def _double_for(ds, cfg):
    rect = cfg.rectify.setup(ds.optical.camera)
    model = GroundTruthPointmapDouble(rect.camera, seed=0)
    register_dataset(model, ds, rect)
    return model


def test_cli_run_matches_streaming_api(on_disk, tmp_path, monkeypatch) -> None:
    ds_path, grid_dir, cfg_path = on_disk
    ds = load_dataset(ds_path)
    cfg = load_fusion_config(cfg_path)
    monkeypatch.setattr(run_cli, "build_backend", lambda *a, **k: _double_for(ds, cfg))
    out = tmp_path / "run"
    rrd = tmp_path / "view.rrd"
    result = CliRunner().invoke(
        build_app(),
        [
            "run",
            str(ds_path),
            "--acoustic",
            str(grid_dir),
            "--out",
            str(out),
            "--backend",
            "stereo",
            "--config",
            str(cfg_path),
            "--device",
            "cpu",
            "--viz",
            f"rrd:{rrd}",
        ],
    )
    assert result.exit_code == 0, result.output
    for name in OUTPUT_FILES:
        assert (out / name).is_file()
    assert rrd.is_file() and rrd.stat().st_size > 1000
    run = json.loads((out / "run.json").read_text())
    assert run["totals"]["frames"] == 16 and run["frames_per_second"] > 0
    assert run["config"]["thresholds"]["tau_k"] == cfg.thresholds.tau_k
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    assert [x["index"] for x in lines] == list(range(16))
    assert {"alpha_match", "alpha_unique", "s_m", "s_p", "inlier_ratio", "ms", "mode"} <= set(
        lines[1]
    )
    kf = np.load(out / "keyframes.npz")
    assert kf["X"].shape[1:] == (72, 96, 3) and len(kf["T_world"]) == len(kf["frame_index"])
    tum = [ln for ln in (out / "trajectory.tum").read_text().splitlines() if not ln.startswith("#")]
    assert len(tum) == len(kf["frame_index"])

    # the streaming API, driven frame by frame
    pipe = cfg.setup(
        _double_for(ds, cfg), GridDepth(load_grid(grid_dir)), ds.optical.camera, device="cpu"
    )
    for f in ds.optical.frames:
        pipe.step(f)
    raw = pipe.point_cloud()[0]
    fit = pipe.refine_depths()  # what `run` does before it exports (refine.enabled)
    pts, cols, _ = pipe.point_cloud()
    # depth consistency on the test double's (consistent) keyframes: next to nothing moves
    assert fit is not None and fit.pairs > 0
    assert fit.residual_after <= fit.residual_before + 1e-9
    assert float(fit.theta.abs().max()) < 0.02
    assert raw.shape == pts.shape
    assert np.percentile(np.linalg.norm(raw - pts, axis=1), 95) < 0.01
    assert run["depth_refine"]["pairs"] == fit.pairs
    pts_cli, cols_cli = read_ply_points(out / "reconstruction.ply")
    assert len(pts) > 500
    # the CLI's map: the optical points, then the acoustic surface where the camera saw nothing
    np.testing.assert_array_equal(pts, pts_cli[: len(pts)])
    np.testing.assert_array_equal(cols, cols_cli[: len(pts)])
    fill = pts_cli[len(pts) :]
    fb = run["fallback"]
    if len(fill):
        assert fb["mode"] == "fill" and fb["points"] == len(fill)
        from scipy.spatial import cKDTree

        assert cKDTree(pts).query(fill)[0].min() > cfg.fallback.fill_distance
        assert not pipe.seen_through(fill, cfg.fallback.fill_free_margin).any()
    else:
        assert fb is None
    assert run["totals"]["points"] == len(pts_cli) and run["totals"]["optical_points"] == len(pts)

    # seen_through: the points half-way along a keyframe's confident rays are free space the
    # camera saw; its surface points, and points 10 cm behind them, are not
    kf0 = pipe.map.keyframes[0]
    T = pipe.world_pose(kf0.keyframe_id)
    m = (kf0.C_mean > cfg.keyframes.export_conf) & torch.isfinite(kf0.X).all(-1)
    X = kf0.X[m].double()
    cam = sim3.act(T, torch.zeros(1, 3, dtype=torch.float64))
    surface = sim3.act(T, X)
    along = (surface - cam) / (surface - cam).norm(dim=-1, keepdim=True)
    half = (cam + 0.5 * (surface - cam)).numpy()
    behind = (surface + 0.10 * along).numpy()
    assert pipe.seen_through(half, 0.05).mean() > 0.95  # a few round off the image edge
    assert pipe.seen_through(surface.numpy(), 0.05).mean() < 0.05
    assert pipe.seen_through(behind, 0.05).mean() < 0.05
    assert pipe.seen_through(np.zeros((0, 3)), 0.05).shape == (0,)

    # free_space_margin: on the test double's consistent keyframes the map keeps (nearly) all
    # of its points; its own half-way points, said to come from keyframe 0, are judged by the
    # other keyframes only
    pts = pipe.point_cloud(free_space=False)[0]
    pipe.config.keyframes.free_space_margin = 0.03
    kept = pipe.point_cloud()[0]
    assert 0.98 * len(pts) <= len(kept) <= len(pts)
    own = np.full(len(half), kf0.keyframe_id)
    assert (
        pipe.seen_through(half, 0.05, keyframe_ids=own).mean()
        < pipe.seen_through(half, 0.05).mean()
    )
    with pytest.raises(ValueError, match="keyframe"):
        pipe.seen_through(half, 0.05, keyframe_ids=own + 1000)
    # all other keyframes may judge (at least as many votes as the nearer ones give), and
    # asking for more votes never removes more
    near1 = pipe.seen_through(half, 0.05, keyframe_ids=own)
    all1 = pipe.seen_through(half, 0.05, keyframe_ids=own, nearer=False)
    all2 = pipe.seen_through(half, 0.05, keyframe_ids=own, nearer=False, votes=2)
    assert near1.sum() <= all1.sum() and all2.sum() <= all1.sum() and not (all2 & ~all1).any()
    pipe.config.keyframes.free_space_judges = "all"
    pipe.config.keyframes.free_space_votes = 2
    assert 0.98 * len(pts) <= len(pipe.point_cloud()[0]) <= len(pts)
    pipe.config.keyframes.free_space_judges = "nearer"
    pipe.config.keyframes.free_space_votes = 1

    # depth_edge_rel: the map loses exactly its keyframes' depth-edge pixels
    pipe.config.keyframes.free_space_margin = None
    pipe.config.keyframes.depth_edge_rel = 0.05
    expected = 0
    for kf in pipe.map.keyframes:
        m = (kf.C_mean > cfg.keyframes.export_conf) & torch.isfinite(kf.X).all(-1)
        z = kf.X.reshape(1, pipe.H, pipe.W, 3)[..., 2]
        expected += int((m & ~depth_edges(z, 3, 0.05).reshape(m.shape)).sum())
    no_edges, _, ids = pipe.point_cloud()
    assert len(no_edges) == expected < len(pts)
    assert set(np.unique(ids)) <= {kf.keyframe_id for kf in pipe.map.keyframes}


def test_acoustic_fill_adds_only_what_the_camera_did_not_see(tmp_path):
    """fill_distance: acoustic surface points near the optical map are left out; all of them
    come back when the optical map misses a region, none when fill is off."""
    from sonar_mast3r.cli.run import acoustic_fallback
    from sonar_mast3r.eval.baselines import grid_surface_points
    from sonar_mast3r.fusion.config import FusionConfig

    ds = synthetic_dataset(4, path_length=0.2)
    grid = analytic_grid()
    surf = grid_surface_points(grid, 0.01, observed_only=True)
    cfg = FusionConfig()
    cfg.fallback.fill_distance = 0.05
    cfg.fallback.fill_free_margin = None  # no pipeline here: its keyframes are tested above
    # the optical map covers the half x < median of the acoustic surface (plus 1 mm noise)
    half = surf[surf[:, 0] < np.median(surf[:, 0])]
    optical = half + np.random.default_rng(0).normal(0, 0.001, half.shape)
    cloud = (optical, np.zeros_like(optical, dtype=np.uint8), None)
    got = acoustic_fallback(cloud, None, grid, ds, cfg)
    assert got.mode == "fill" and got.colors.shape == got.points.shape
    from scipy.spatial import cKDTree

    d = cKDTree(optical).query(got.points)[0]
    assert d.min() > 0.05
    # every acoustic point farther than 5 cm from the optical half is there
    far = cKDTree(optical).query(surf)[0] > 0.05
    assert len(got.points) == far.sum() > 0
    cfg.fallback.fill_distance = None
    assert acoustic_fallback(cloud, None, grid, ds, cfg) is None
    cfg.fallback.mode = "none"
    assert acoustic_fallback(cloud, None, grid, ds, cfg) is None


def load_grid(d):
    from sonar_mast3r.io.grid import OccupancyGrid

    return OccupancyGrid.load(d)


def test_cli_errors_are_typed(on_disk, tmp_path) -> None:
    ds_path, grid_dir, _ = on_disk
    r = CliRunner().invoke(
        build_app(),
        [
            "run",
            str(ds_path),
            "--acoustic",
            str(grid_dir),
            "--out",
            str(tmp_path / "o"),
            "--backend",
            "mast3r",
        ],
    )
    assert r.exit_code != 0
    assert "checkpoint" in str(r.exception) + r.output
    # an --out that names a file fails before any work, not after the fusion
    afile = tmp_path / "afile"
    afile.write_text("")
    args = ["run", str(ds_path), "--acoustic", str(grid_dir), "--out", str(afile)]
    r = CliRunner().invoke(build_app(), args)
    assert isinstance(r.exception, ConfigError) and "not a folder" in str(r.exception)
    # so does a --viz that cannot be recorded, with nothing written
    for viz, match in [
        ("rrd:", "must be"),
        ("rrd: ", "must be"),
        ("foo", "must be"),
        (f"rrd:{tmp_path}", "is a folder"),
    ]:
        out = tmp_path / "v"
        args = ["run", str(ds_path), "--acoustic", str(grid_dir), "--out", str(out), "--viz", viz]
        r = CliRunner().invoke(build_app(), args)
        assert isinstance(r.exception, ConfigError) and match in str(r.exception), viz
        assert not out.exists()


def test_cli_falls_back_to_the_acoustic_model_when_optics_fail(on_disk, tmp_path, monkeypatch):
    ds_path, grid_dir, cfg_path = on_disk
    ds = load_dataset(ds_path)
    blind = tmp_path / "blind.yaml"  # tau_i out of reach: the pipeline never initialises
    blind.write_text(yaml.safe_dump({"inherit": str(cfg_path), "thresholds": {"tau_i": 1e9}}))
    cfg = load_fusion_config(blind)
    monkeypatch.setattr(run_cli, "build_backend", lambda *a, **k: _double_for(ds, cfg))
    args = ["--acoustic", str(grid_dir), "--config", str(blind), "--device", "cpu"]
    out = tmp_path / "run"
    result = CliRunner().invoke(build_app(), ["run", str(ds_path), "--out", str(out), *args])
    assert result.exit_code == 0, result.output
    run = json.loads((out / "run.json").read_text())
    assert run["fallback"]["source"] == "acoustic" and "0 points" in run["fallback"]["reason"]
    assert run["totals"]["optical_points"] == 0 and run["totals"]["keyframes"] == 0
    pts, cols = read_ply_points(out / "reconstruction.ply")
    assert cols.shape == pts.shape and cols.dtype == np.uint8
    grid = load_grid(grid_dir)
    assert len(pts) > 100 and run["totals"]["points"] == len(pts)
    # the points lie on the acoustic grid's occupied voxels
    idx = np.floor((pts - grid.origin) / grid.voxel_size + 1e-6).astype(int)
    idx = np.clip(idx, 0, np.array(grid.shape) - 1)
    near = np.zeros(len(pts), bool)
    for off in np.ndindex(3, 3, 3):  # a surface sample sits on a face: allow the neighbour
        j = np.clip(idx + np.array(off) - 1, 0, np.array(grid.shape) - 1)
        near |= grid.occupied[j[:, 0], j[:, 1], j[:, 2]]
    assert near.all()
    # fallback off: the empty optical map is written as it is
    off = tmp_path / "off.yaml"
    off.write_text(yaml.safe_dump({"inherit": str(blind), "fallback": {"mode": "none"}}))
    out2 = tmp_path / "run2"
    args2 = ["--acoustic", str(grid_dir), "--config", str(off), "--device", "cpu"]
    result = CliRunner().invoke(build_app(), ["run", str(ds_path), "--out", str(out2), *args2])
    assert result.exit_code == 0, result.output
    assert json.loads((out2 / "run.json").read_text())["fallback"] is None
    assert len(read_ply_points(out2 / "reconstruction.ply")[0]) == 0


@pytest.mark.parametrize(
    ("kwargs", "what"),
    [
        ({"max_frames": 0}, "max_frames"),
        ({"max_frames": -3}, "max_frames"),
        ({"speed": 0.0}, "speed"),
        ({"speed": float("nan")}, "speed"),
    ],
)
def test_execute_refuses_bad_frame_counts_and_speeds(tmp_path, kwargs, what):
    """The Python entry point checks what the CLI's option ranges check (0 frames used to mean
    all of them, -3 the last three, speed 0 a division by zero) before reading anything."""
    with pytest.raises(ConfigError, match=what):
        run_cli.execute(tmp_path / "missing", out=tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()
    from sonar_mast3r.fusion.pipeline import run_realtime

    with pytest.raises(ConfigError, match="speed"):
        run_realtime(None, [], speed=0.0)  # type: ignore[arg-type]


def test_cli_realtime_replay_drops_what_it_cannot_keep_up_with(on_disk, tmp_path, monkeypatch):
    """`run --realtime --speed 1000`: the frames are replayed 1000x faster than recorded, so
    the pipeline cannot keep up and records the frames it skipped; run.json says so."""
    ds_path, grid_dir, cfg_path = on_disk
    ds = load_dataset(ds_path)
    cfg = load_fusion_config(cfg_path)
    monkeypatch.setattr(run_cli, "build_backend", lambda *a, **k: _double_for(ds, cfg))
    out = tmp_path / "rt"
    args = ["run", str(ds_path), "--acoustic", str(grid_dir), "--out", str(out)]
    args += ["--config", str(cfg_path), "--device", "cpu", "--realtime", "--speed", "1000"]
    result = CliRunner().invoke(build_app(), args)
    assert result.exit_code == 0, result.output
    run = json.loads((out / "run.json").read_text())
    assert run["realtime"] is True and run["speed"] == 1000.0
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    assert [x["index"] for x in lines] == list(range(16))  # every frame has a record
    dropped = [x for x in lines if x["mode"] == "dropped"]
    assert dropped and all("real time" in x["note"] for x in dropped)
    assert lines[-1]["mode"] != "dropped"  # the newest frame is always processed
    bad = CliRunner().invoke(build_app(), [*args[:-1], "0"])
    assert bad.exit_code == 2 and "speed" in bad.output  # refused by the option range
