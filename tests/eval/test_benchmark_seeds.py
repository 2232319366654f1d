"""The multi-seed summary of the turbidity benchmark (pure functions, synthetic rows)."""

from __future__ import annotations

import pytest

from sonar_mast3r.eval.benchmark import (
    Row,
    group_means,
    seeds_markdown,
    summarize_seeds,
)


def _row(preset, method, size, chamfer, objects, produced=True, ntu=0.5):
    n_det = sum(v is not None for v in objects.values())
    return Row(
        preset,
        ntu,
        method,
        produced,
        n_det,
        len(objects),
        size,
        size,
        chamfer,
        None,
        None,
        1.0,
        "",
        objects,
    )


@pytest.fixture
def rows_by_seed():
    return {
        0: [
            _row("A", "sonar-mast3r", 6.0, 20.0, {"brick": 8.0, "mug": 4.0}),
            _row("C", "sonar-mast3r", 10.0, 30.0, {"brick": 10.0, "mug": -10.0}, ntu=2.61),
            _row("E", "sonar-mast3r", 40.0, 60.0, {"brick": 40.0, "mug": None}, ntu=5.41),
            _row("C", "optical-only", None, None, {"brick": None, "mug": None}, False, 2.61),
        ],
        1: [
            _row("A", "sonar-mast3r", 2.0, 22.0, {"brick": 2.0, "mug": -2.0}),
            _row("C", "sonar-mast3r", 14.0, 26.0, {"brick": 14.0, "mug": None}, ntu=2.61),
            _row("E", "sonar-mast3r", 30.0, 50.0, {"brick": 30.0, "mug": 30.0}, ntu=5.41),
            _row("C", "optical-only", 50.0, 40.0, {"brick": 50.0, "mug": None}, ntu=2.61),
        ],
    }


def test_summary_per_preset_mean_range_and_objects(rows_by_seed):
    stats = {(s.preset, s.method): s for s in summarize_seeds(rows_by_seed)}
    a = stats[("A", "sonar-mast3r")]
    assert a.seeds == [0, 1] and a.produced == 2
    assert (a.size_error_pct.mean, a.size_error_pct.min, a.size_error_pct.max) == (4.0, 2.0, 6.0)
    assert a.chamfer_mm.mean == pytest.approx(21.0)
    assert a.objects["brick"].mean == pytest.approx(5.0)
    assert a.objects["mug"].mean == pytest.approx(1.0)
    # an object seen by one seed only: its error is that seed's, counted once
    c = stats[("C", "sonar-mast3r")]
    assert c.objects["mug"].n == 1 and c.objects["mug"].mean == -10.0
    assert c.detected == 3 and c.objects_total == 4
    # a method without a map at one seed: averaged over the seed that had one
    o = stats[("C", "optical-only")]
    assert o.produced == 1 and o.size_error_pct.n == 1 and o.size_error_pct.mean == 50.0
    assert o.per_seed[0] == (None, None)


def test_group_means_over_runs_count_runs_without_a_map(rows_by_seed):
    g = group_means(summarize_seeds(rows_by_seed))
    ad = g["sonar-mast3r"]["A-D"]
    assert ad["runs"] == 4 and ad["with_map"] == 4
    assert ad["size_error_pct"] == pytest.approx((6 + 10 + 2 + 14) / 4)
    assert ad["chamfer_mm"] == pytest.approx((20 + 30 + 22 + 26) / 4)
    assert g["sonar-mast3r"]["E-H"]["size_error_pct"] == pytest.approx(35.0)
    oo = g["optical-only"]["A-D"]
    assert (oo["runs"], oo["with_map"], oo["size_error_pct"]) == (2, 1, 50.0)
    assert "E-H" not in g["optical-only"]  # it never ran there
    # a map that detected nothing counts as a map, and the size mean says it is not in it
    rows_by_seed[1].append(_row("G", "optical-only", None, 70.0, {"brick": None}, ntu=11.31))
    gh = group_means(summarize_seeds(rows_by_seed))["optical-only"]["E-H"]
    assert (gh["runs"], gh["with_map"], gh["with_sizes"], gh["size_error_pct"]) == (1, 1, 0, None)
    assert gh["chamfer_mm"] == 70.0


def test_seeds_markdown_lists_groups_presets_and_objects(rows_by_seed):
    md = seeds_markdown(summarize_seeds(rows_by_seed))
    assert "| sonar-mast3r | A-D | 4 | 4 | 4 | 8.0 | 24.5 |" in md
    assert "| A | 0.5 | sonar-mast3r | 2/2 | 4/4 | 4.0 (2.0..6.0) |" in md
    assert "| 6.0 / 20.0 | 2.0 / 22.0 |" in md
    assert "| C | 2.61 | optical-only | 1/2 | 1/4 |" in md and "| no map |" in md
    assert "| A | sonar-mast3r | +5.0 (+2.0..+8.0) | +1.0 (-2.0..+4.0) |" in md


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--methods", "sonar-mast3r,oasis"], "--methods"),
        (["--seed", "1", "--seed", "1"], "each seed once"),
        (["--presets", "AZ"], "unknown letters"),
        (["--presets", ""], "unknown letters"),
        (["--config", "no-such-fusion.yaml"], "no such file"),
    ],
)
def test_benchmark_cli_rejects_bad_options_before_simulating(tmp_path, args, message):
    from typer.testing import CliRunner

    from sonar_mast3r.cli.main import build_app
    from sonar_mast3r.errors import ConfigError

    out = tmp_path / "bench"
    res = CliRunner().invoke(build_app(), ["benchmark", "turbidity", "--out", str(out), *args])
    assert res.exit_code != 0
    assert isinstance(res.exception, ConfigError) and message in str(res.exception)
    assert not out.exists()  # nothing simulated, nothing written


def test_benchmark_and_demo_reject_an_unknown_device_before_writing(tmp_path):
    from typer.testing import CliRunner

    from sonar_mast3r.cli.main import build_app
    from sonar_mast3r.errors import DeviceError

    for cmd in (["benchmark", "turbidity"], ["demo", "--backend", "stereo"]):
        out = tmp_path / cmd[0]
        res = CliRunner().invoke(build_app(), [*cmd, "--out", str(out), "--device", "foo"])
        assert isinstance(res.exception, DeviceError) and "unknown device" in str(res.exception)
        assert not out.exists()


def test_run_over_seeds_writes_one_folder_per_seed_and_the_summary(
    tmp_path, monkeypatch, rows_by_seed
):
    """The orchestration, with each seed's benchmark replaced by its known rows (a test
    double: the benchmark itself runs in minutes, see docs/evaluation.md)."""
    import json

    from sonar_mast3r.eval import benchmark as bm

    calls = []

    def one_seed(cfg, out):
        calls.append((cfg.seed, out))
        out.mkdir(parents=True)
        return rows_by_seed[cfg.seed]

    monkeypatch.setattr(bm, "run_turbidity_benchmark", one_seed)
    cfg = bm.BenchmarkConfig(quick=True, presets=tuple("ACE"))
    stats = bm.run_turbidity_seeds(cfg, [0, 1], tmp_path)
    assert calls == [(0, tmp_path / "seed-0"), (1, tmp_path / "seed-1")]
    assert len(stats) == 4
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["seeds"] == [0, 1]
    assert summary["groups"]["sonar-mast3r"]["A-D"]["size_error_pct"] == pytest.approx(8.0)
    md = (tmp_path / "summary.md").read_text()
    assert md.startswith("# Turbidity benchmark over seeds")
    assert "seeds 0, 1" in md and "![error against turbidity](summary.png)" in md
    assert (tmp_path / "summary.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="repeat"):
        bm.run_turbidity_seeds(cfg, [1, 1], tmp_path / "again")


def test_the_recorded_config_says_what_was_run():
    from sonar_mast3r.eval.benchmark import BenchmarkConfig, effective_config

    quick = effective_config(BenchmarkConfig(quick=True))
    assert quick.fusion_preset == "fusion_stereo"
    assert (quick.camera_rate_hz, quick.sonar_frames) == (3.0, 120)  # the demo scene's
    full = effective_config(BenchmarkConfig(fusion_preset="mine.yaml"))
    assert full.fusion_preset == "mine.yaml" and (full.camera_rate_hz, full.sonar_frames) == (
        2.0,
        200,
    )
