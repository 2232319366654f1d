from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.eval.evaluate import EvalConfig, PreparedGroundTruth, evaluate_run
from sonar_mast3r.eval.report import write_report
from sonar_mast3r.eval.rundir import load_run, write_ply_points
from sonar_mast3r.io.camera import CameraFrame, PinholeCamera
from sonar_mast3r.io.dataset import Dataset, GroundTruth, OpticalPass
from sonar_mast3r.io.grid import OccupancyGrid
from tests.eval.conftest import noisy_samples

CFG = EvalConfig(surface_spacing=0.004, max_points=30_000, icp_points=10_000)


def _camera_path(n=12):
    T = np.tile(np.eye(4), (n, 1, 1))
    a = np.linspace(0, np.pi, n)
    T[:, :3, 3] = np.stack([0.2 + 0.4 * np.cos(a), 0.4 * np.sin(a), 0.5 + 0 * a], 1)
    T[:, :3, :3] = Rotation.from_euler("x", np.full((n, 1), 180.0), degrees=True).as_matrix()
    return np.arange(n) * 0.5, T


def _dataset(gt: GroundTruth, tmp: Path) -> Dataset:
    t, T = _camera_path()
    cam = PinholeCamera(8, 6, 5.0, 5.0, 3.5, 2.5)
    frames = [
        CameraFrame(np.zeros((6, 8, 3), np.uint8), float(t[i]), T[i], i) for i in range(len(t))
    ]
    gt2 = GroundTruth(gt.scene_mesh_path, gt.objects, gt.occupancy, None, T.copy())
    return Dataset(
        tmp, "toy", optical=OpticalPass(cam, frames), ground_truth=gt2, metadata={"ntu": 2.61}
    )


def _write_run(d: Path, pts, poses, times, metric=True):
    d.mkdir(parents=True, exist_ok=True)
    write_ply_points(d / "reconstruction.ply", pts, np.full((len(pts), 3), 128, np.uint8))
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    lines = [
        " ".join(f"{v:.9f}" for v in [times[i], *poses[i, :3, 3], *q[i]]) for i in range(len(times))
    ]
    (d / "trajectory.tum").write_text("\n".join(lines) + "\n")
    (d / "run.json").write_text(json.dumps({"method": "toy", "metric": metric}))
    (d / "frames.jsonl").write_text('{"mode": "init"}\n{"mode": "keyframe"}\n{"mode": "track"}\n')


@pytest.fixture(scope="module")
def prepared(toy_gt):
    return PreparedGroundTruth(toy_gt, CFG)


def test_metric_run_end_to_end(tmp_path, toy_gt, toy_mesh, prepared):
    ds = _dataset(toy_gt, tmp_path)
    t, T = _camera_path()
    pts = noisy_samples(toy_mesh, 60_000, 0.0005)
    _write_run(tmp_path / "run", pts, T[::2], t[::2])
    res = evaluate_run(load_run(tmp_path / "run"), ds, prepared=prepared)
    assert res.method == "toy" and res.produced
    assert res.scene.fscore["1cm"] > 0.95
    assert res.trajectory.ate_rmse < 1e-6 and res.trajectory.n_poses == 6
    assert res.mean_size_error_pct < 3
    res.write(tmp_path / "run" / "metrics.json")
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["schema"] == "sonar-mast3r/metrics/v1"
    assert m["dataset"]["ntu"] == 2.61 and m["run"]["frame_modes"]["keyframe"] == 1
    assert m["object_sizes"]["objects"][0]["name"] == "box"
    rep = write_report(res, toy_gt.objects, tmp_path / "report")
    text = rep.read_text()
    assert "Object sizes" in text and "| box |" in text
    assert (tmp_path / "report" / "recon_views.png").stat().st_size > 10_000
    assert (tmp_path / "report" / "object_sizes.png").stat().st_size > 5_000


def test_similarity_alignment_recovers_unscaled_run(tmp_path, toy_gt, toy_mesh, prepared):
    ds = _dataset(toy_gt, tmp_path)
    t, T = _camera_path()
    # the run lives in an arbitrary frame at 1/3 scale (an optical-only method)
    S = np.eye(4)
    S[:3, :3] = (1 / 3) * Rotation.from_rotvec([0.2, -0.1, 0.9]).as_matrix()
    S[:3, 3] = [1.0, 2.0, -0.5]
    pts = noisy_samples(toy_mesh, 60_000, 0.0005) @ S[:3, :3].T + S[:3, 3]
    Te = np.einsum("ij,njk->nik", S, T)
    Te[:, :3, :3] *= 3
    # small trajectory error so the ICP refinement has something to do
    Te[:, :3, 3] += np.random.default_rng(0).normal(0, 0.003, (len(Te), 3))
    _write_run(tmp_path / "run", pts, Te, t, metric=False)
    res = evaluate_run(load_run(tmp_path / "run"), ds, prepared=prepared)
    assert res.alignment["kind"] == "sim3" and res.alignment["icp"] == "symmetric"
    assert res.alignment["scale"] == pytest.approx(3.0, rel=0.01)
    assert res.scene.fscore["1cm"] > 0.95
    assert res.mean_size_error_pct < 3
    assert res.trajectory.ate_rmse < 0.02
    # without a map the trajectory is aligned on its own, not left in its frame
    (tmp_path / "run" / "reconstruction.ply").unlink()
    write_ply_points(tmp_path / "run" / "reconstruction.ply", np.zeros((0, 3)))
    res = evaluate_run(load_run(tmp_path / "run"), ds, prepared=prepared)
    assert not res.produced and res.trajectory.alignment == "sim3"
    assert res.trajectory.scale == pytest.approx(3.0, rel=0.01) and res.trajectory.ate_rmse < 0.02


def test_points_outside_the_roi_are_counted_not_scored(tmp_path, toy_gt, toy_mesh, prepared):
    """The GT is sampled inside the ROI only: points beyond it are left out (and counted)."""
    ds = _dataset(toy_gt, tmp_path)
    t, T = _camera_path()
    pts = noisy_samples(toy_mesh, 20_000, 0.0005)  # fewer than CFG.max_points: all scored
    inside = np.all((pts >= CFG.roi_lo) & (pts <= CFG.roi_hi), axis=1)
    far = pts[inside][:5000] + np.array([0.0, 0.0, -0.3])  # below the ROI's floor
    _write_run(tmp_path / "run", np.concatenate([pts, far]), T[::2], t[::2])
    res = evaluate_run(load_run(tmp_path / "run"), ds, prepared=prepared)
    assert res.points_outside_roi == (~inside).sum() + 5000
    assert res.scene.n_points == inside.sum() and res.scene.fscore["1cm"] > 0.95
    from sonar_mast3r.eval.report import summary_markdown

    assert f"{res.points_outside_roi} points lie outside the ROI" in summary_markdown(res)


@pytest.fixture(scope="module")
def layered_run(tmp_path_factory, toy_mesh):
    """An unscaled map with a misregistered second layer (40 % of the points again, 12 cm up
    and 20 % larger) and an exact trajectory."""
    d = tmp_path_factory.mktemp("layered") / "run"
    t, T = _camera_path()
    pts = noisy_samples(toy_mesh, 60_000, 0.0005)
    rng = np.random.default_rng(2)
    layer = pts[rng.random(len(pts)) < 0.4] * 1.2 + [0.0, 0.0, 0.12]
    _write_run(d, np.concatenate([pts, layer]), T, t, metric=False)
    return load_run(d)


@pytest.mark.parametrize(
    ("icp", "lo", "hi"),
    [("one-sided", 0.0, 0.95), ("symmetric", 0.95, 1.0), ("rigid", 1.0 - 1e-6, 1.0 + 1e-6)],
)
def test_icp_modes_on_a_partly_wrong_map(tmp_path, toy_gt, layered_run, icp, lo, hi):
    """The one-sided ICP shrinks the map onto the GT surface (scale < 0.95), the symmetric
    one much less, the rigid one keeps the trajectory's scale."""
    ds = _dataset(toy_gt, tmp_path)
    prepared = PreparedGroundTruth(toy_gt, CFG.model_copy(update={"icp": icp}))
    res = evaluate_run(layered_run, ds, prepared=prepared)
    assert res.alignment["icp"] == icp
    assert lo <= res.alignment["scale"] <= hi


def test_symmetric_icp_has_the_lowest_chamfer(tmp_path, toy_gt, layered_run):
    ds = _dataset(toy_gt, tmp_path)
    chamfer = {}
    for icp in ("symmetric", "one-sided", "rigid"):
        prepared = PreparedGroundTruth(toy_gt, CFG.model_copy(update={"icp": icp}))
        chamfer[icp] = evaluate_run(layered_run, ds, prepared=prepared).scene.chamfer_l1
    assert chamfer["symmetric"] < min(chamfer["one-sided"], chamfer["rigid"])


def test_no_reconstruction_and_grid_only(tmp_path, toy_gt, prepared):
    with pytest.raises(DatasetError, match=r"no reconstruction\.ply"):
        load_run(tmp_path)
    ds = _dataset(toy_gt, tmp_path)
    occ = np.zeros((40, 40, 10), bool)
    occ[10:20, 10:20, 1] = True
    OccupancyGrid(occ, np.array([-0.4, -0.6, -0.05]), 0.03).save(tmp_path / "occupancy.npz")
    res = evaluate_run(load_run(tmp_path), ds, prepared=prepared)
    assert not res.produced and res.occupancy_surface is not None
    # every voxel of this grid holds floor: all are right, and they are 100 of the 1343
    # voxels the GT surface occupies at 3 cm
    occ_m = res.occupancy_surface
    assert occ_m.precision == 1.0 and occ_m.n_pred == 100
    assert occ_m.recall == pytest.approx(100 / occ_m.n_ref) and occ_m.iou == occ_m.recall
    assert not any(r.detected for r in res.sizes.rows)
    res.write(tmp_path / "metrics.json")
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["reconstruction_produced"] is False and m["surface"]["scene"] is None
    assert m["method"] == "acoustic grid"  # not a fusion run that failed
    from sonar_mast3r.eval.report import summary_markdown

    assert "occupancy grid only" in summary_markdown(res)


def test_evaluate_command(tmp_path, toy_gt, toy_mesh):
    """``sonar-mast3r evaluate``: the command's metrics.json is the API's result for the same
    spacing, ``--align sim3`` undoes a scaled run, bad options fail before any work."""
    from typer.testing import CliRunner

    from sonar_mast3r.cli.main import build_app
    from sonar_mast3r.errors import ConfigError
    from sonar_mast3r.io.native import write_native

    root = write_native(_dataset(toy_gt, tmp_path / "src"), tmp_path / "gt")
    t, T = _camera_path()
    pts = noisy_samples(toy_mesh, 30_000, 0.0005)
    _write_run(tmp_path / "run", pts, T[::2], t[::2])
    app = build_app()
    args = ["evaluate", str(tmp_path / "run"), "--gt", str(root), "--spacing", "0.004"]
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "scored"), "--no-report"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "scored" / "metrics.json").read_text())
    assert not (tmp_path / "scored" / "report.md").exists()
    assert not (tmp_path / "run" / "metrics.json").exists()  # --out, not RUN_DIR
    from sonar_mast3r.io.loader import load_dataset

    ds = load_dataset(root)
    api = evaluate_run(
        load_run(tmp_path / "run"),
        ds,
        prepared=PreparedGroundTruth.from_dataset(ds, EvalConfig(surface_spacing=0.004)),
    )
    assert m["surface"]["scene"]["chamfer_l1"] == pytest.approx(api.scene.chamfer_l1, rel=1e-6)
    assert m["object_sizes"]["mean_abs_pct_error"] == pytest.approx(api.mean_size_error_pct)
    assert m["surface"]["scene"]["chamfer_l1"] < 0.005 and "box" in res.output  # 4 mm GT grid

    # a run 1.3x too large, scored after a similarity alignment: the report goes to RUN_DIR
    Ts = T[::2].copy()
    Ts[:, :3, 3] *= 1.3
    _write_run(tmp_path / "big", 1.3 * pts, Ts, t[::2], metric=False)
    big = ["evaluate", str(tmp_path / "big"), "--gt", str(root), "--spacing", "0.004"]
    res = CliRunner().invoke(app, [*big, "--align", "sim3"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "big" / "metrics.json").read_text())
    assert m["alignment"]["scale"] == pytest.approx(1 / 1.3, rel=0.01)
    assert m["surface"]["scene"]["chamfer_l1"] < 0.005
    assert (tmp_path / "big" / "report.md").is_file()

    for bad, what in (
        (["--align", "umeyama"], "--align"),
        (["--spacing", "0"], "--spacing"),
        (["--spacing", "inf"], "--spacing"),  # one sample: metrics of nothing
    ):
        res = CliRunner().invoke(app, [*args, *bad])
        assert isinstance(res.exception, ConfigError) and what in str(res.exception)


def test_surface_spacing_must_be_finite():
    import math

    from pydantic import ValidationError

    for bad in (math.inf, math.nan, 0.0):
        with pytest.raises(ValidationError):
            EvalConfig(surface_spacing=bad)
