"""An output place that cannot be written fails before the work, with a ConfigError."""

from __future__ import annotations

import tempfile

import pytest

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.io.atomic import check_output_dir
from sonar_mast3r.io.native import check_target


def test_out_below_a_file(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        check_output_dir(f / "sub" / "out")
    with pytest.raises(ConfigError, match="not a folder"):
        check_target(f / "ds", overwrite=False)


def test_unwritable_place(tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    with pytest.raises(ConfigError, match=r"cannot write in .*Permission denied"):
        check_output_dir(tmp_path / "a" / "b")
    with pytest.raises(ConfigError, match=r"cannot write in .*Permission denied"):
        check_target(tmp_path / "ds", overwrite=False)
    assert not (tmp_path / "a").exists()  # the check creates nothing


def test_writable_place_creates_nothing(tmp_path):
    assert check_output_dir(tmp_path / "new" / "out") == tmp_path / "new" / "out"
    assert check_target(tmp_path / "ds", overwrite=False) == tmp_path / "ds"
    assert list(tmp_path.iterdir()) == []
