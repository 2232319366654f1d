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
