from __future__ import annotations

import pytest

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.eval.demo import fusion_config_file, resolve_backend


def test_backend_choice(monkeypatch, tmp_path):
    monkeypatch.delenv("SONAR_MAST3R_CHECKPOINT", raising=False)
    assert resolve_backend("auto", None) == ("stereo", None)
    ck = tmp_path / "w.safetensors"
    assert resolve_backend("auto", ck) == ("mast3r", ck)
    monkeypatch.setenv("SONAR_MAST3R_CHECKPOINT", str(ck))
    assert resolve_backend("auto", None) == ("mast3r", ck)
    monkeypatch.delenv("SONAR_MAST3R_CHECKPOINT")
    with pytest.raises(ConfigError, match="checkpoint"):
        resolve_backend("mast3r", None)


def test_stereo_runs_at_the_camera_resolution(tmp_path):
    from sonar_mast3r.fusion.config import load_fusion_config

    cfg = load_fusion_config(
        fusion_config_file(tmp_path, "stereo", "fusion_realtime_cpu", 256, 192)
    )
    assert (cfg.rectify.width, cfg.rectify.height) == (256, 192)
    assert (
        cfg.matching.query_stride == load_fusion_config("fusion_realtime_cpu").matching.query_stride
    )
    assert fusion_config_file(tmp_path, "mast3r", "fusion", 256, 192) == "fusion"


def test_a_fusion_config_of_ones_own_reaches_the_run_and_is_checked_early(tmp_path):
    from sonar_mast3r.eval.demo import check_fusion_config
    from sonar_mast3r.fusion.config import load_fusion_config

    mine = tmp_path / "mine.yaml"
    mine.write_text("inherit: fusion_stereo\nkeyframes: {export_conf: 2.5}\n")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = load_fusion_config(fusion_config_file(run_dir, "stereo", str(mine), 256, 192))
    assert cfg.keyframes.export_conf == 2.5
    assert (cfg.rectify.width, cfg.rectify.height) == (256, 192)
    assert cfg.graph.world_poses == load_fusion_config("fusion_stereo").graph.world_poses
    check_fusion_config(mine)
    check_fusion_config("fusion_realtime_cpu")
    with pytest.raises(ConfigError, match="no such file and no packaged preset"):
        check_fusion_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="no such file"):
        fusion_config_file(run_dir, "stereo", "fusion_stero", 256, 192)
    mine.write_text("inherit: fusion_stereo\nkeyframes: {export_cof: 2.5}\n")
    with pytest.raises(ConfigError, match="export_cof"):
        check_fusion_config(mine)


def test_stereo_config_reaches_the_backend_and_is_checked_early(tmp_path):
    from sonar_mast3r.cli.run import build_backend
    from sonar_mast3r.eval.demo import check_stereo_config

    assert build_backend("stereo", None, "cpu").config.flow_preset == "medium"
    assert build_backend("stereo", None, "cpu", "stereo_fast").config.flow_preset == "fast"
    mine = tmp_path / "mine.yaml"
    mine.write_text("flow_smoothness: 3.0\n")
    assert build_backend("stereo", None, "cpu", mine).config.flow_smoothness == 3.0
    with pytest.raises(ConfigError, match="stereo backend"):
        build_backend("mast3r", tmp_path / "w.safetensors", "cpu", "stereo_fast")
    # The demo and the benchmark read it before they simulate anything.
    check_stereo_config("stereo", None)
    mine.write_text("flow_smoothnes: 3.0\n")
    with pytest.raises(ConfigError, match="flow_smoothnes"):
        check_stereo_config("stereo", mine)
    with pytest.raises(ConfigError, match="stereo backend only"):
        check_stereo_config("mast3r", "stereo_fast")


def test_demo_cli_rejects_a_missing_fusion_config_before_simulating(tmp_path):
    from typer.testing import CliRunner

    from sonar_mast3r.cli.main import build_app

    out = tmp_path / "demo"
    res = CliRunner().invoke(
        build_app(), ["demo", "--out", str(out), "--backend", "stereo", "--config", "nope.yaml"]
    )
    assert isinstance(res.exception, ConfigError) and "nope.yaml" in str(res.exception)
    assert not out.exists()
