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


def test_staged_outputs_replace_the_old_set_together(tmp_path):
    from sonar_mast3r.io.atomic import staged_outputs, write_json, write_text

    write_text(tmp_path / "a.txt", "old a")
    write_text(tmp_path / "b.json", "old b")
    with pytest.raises(RuntimeError, match="disk full"), staged_outputs(tmp_path) as stage:
        write_text(stage("a.txt"), "new a")
        raise RuntimeError("disk full")  # before b.json was written
    assert (tmp_path / "a.txt").read_text() == "old a"  # not mixed with the old b.json
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.json"]  # no leftovers

    with pytest.raises(FileNotFoundError, match="never written"), staged_outputs(tmp_path) as s:
        write_text(s("a.txt"), "new a")
        s("b.json")
    assert (tmp_path / "a.txt").read_text() == "old a"

    with staged_outputs(tmp_path) as stage:
        p = stage("b.json")
        assert p.suffix == ".json" and p.name.startswith(".")  # hidden, format suffix kept
        write_text(stage("a.txt"), "new a")
        write_json(p, {"b": 2})
    assert (tmp_path / "a.txt").read_text() == "new a"
    assert (tmp_path / "b.json").read_text().strip().startswith("{")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.json"]
    with pytest.raises(ValueError, match="plain file name"), staged_outputs(tmp_path) as stage:
        stage("sub/c.txt")
