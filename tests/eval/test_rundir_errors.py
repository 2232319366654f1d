"""A damaged run folder is a DatasetError naming the file, never an untyped exception."""

from __future__ import annotations

import numpy as np
import pytest

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.eval.rundir import load_run, write_ply_points
from sonar_mast3r.eval.trajectory import read_tum


@pytest.fixture
def run_dir(tmp_path):
    write_ply_points(tmp_path / "reconstruction.ply", np.zeros((4, 3)))
    return tmp_path


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("run.json", b"[1, 2]", "expected a JSON object"),
        ("run.json", b"\xff\xfe{}", "not valid JSON"),
        ("frames.jsonl", b'{"mode": "init"}\n\xff\n', "not a UTF-8"),
        ("trajectory.tum", b"\xff\xfe", "not a text TUM"),
        ("trajectory.tum", b"0 nan 0 0 0 0 0 1\n", "NaN or infinite"),
    ],
)
def test_damaged_run_files(run_dir, name, content, match):
    (run_dir / name).write_bytes(content)
    with pytest.raises(DatasetError, match=match) as e:
        load_run(run_dir)
    assert name in str(e.value)


def test_tum_field_count(tmp_path):
    p = tmp_path / "t.tum"
    p.write_text("0 1 2 3\n")
    with pytest.raises(DatasetError, match="expected 8 numbers, got 4"):
        read_tum(p)
