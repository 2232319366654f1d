"""Every config reader turns a file that is not text (or a bad ``inherit:``) into a ConfigError."""

from __future__ import annotations

import pytest

from sonar_mast3r.acoustic.carve import CarveConfig
from sonar_mast3r.cli.checkpoint import _read_config
from sonar_mast3r.errors import ConfigError
from sonar_mast3r.fusion.config import load_fusion_config
from sonar_mast3r.models.stereo import load_stereo_config
from sonar_mast3r.sim.config import load_config

READERS = [load_fusion_config, CarveConfig.from_yaml, load_config, load_stereo_config, _read_config]


@pytest.mark.parametrize("read", READERS)
def test_binary_config_is_a_config_error(tmp_path, read):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"\xff\xfe\x00 not text")
    with pytest.raises(ConfigError, match=r"bad\.yaml"):
        read(bad)


@pytest.mark.parametrize("value", ["5", "[a, b]", "{x: 1}"])
def test_fusion_inherit_must_be_a_name(tmp_path, value):
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"inherit: {value}\n")
    with pytest.raises(ConfigError, match="'inherit' must be"):
        load_fusion_config(bad)
