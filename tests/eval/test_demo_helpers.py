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
