"""Layout detection of load_dataset, including the ROS hook."""

from __future__ import annotations

import sys
import types

import pytest

from sonar_mast3r.errors import DatasetError, RecordingError
from sonar_mast3r.io.loader import detect_layout, load_dataset


def test_detect_layouts(tmp_path):
    (tmp_path / "nat").mkdir()
    (tmp_path / "nat" / "meta.json").write_text("{}")
    (tmp_path / "oas").mkdir()
    (tmp_path / "oas" / "son_poses.pkl").write_bytes(b"")
    (tmp_path / "bag2").mkdir()
    (tmp_path / "bag2" / "metadata.yaml").write_text("")
    (tmp_path / "bag2" / "bag2_0.mcap").write_bytes(b"")
    (tmp_path / "x.bag").write_bytes(b"")
    (tmp_path / "x.txt").write_text("")
    (tmp_path / "x.oculus").write_bytes(b"")
    assert detect_layout(tmp_path / "nat") == "native"
    assert detect_layout(tmp_path / "nat" / "meta.json") == "native"
    assert detect_layout(tmp_path / "oas") == "oasis"
    assert detect_layout(tmp_path / "bag2") == "ros"
    (tmp_path / "zst").mkdir()  # a file-compressed rosbag2 folder
    (tmp_path / "zst" / "metadata.yaml").write_text("")
    (tmp_path / "zst" / "zst_0.db3.zstd").write_bytes(b"")
    assert detect_layout(tmp_path / "zst") == "ros"
    assert detect_layout(tmp_path / "x.bag") == "ros"
    with pytest.raises(DatasetError, match="ROS recording"):
        detect_layout(tmp_path / "x.txt")
    with pytest.raises(DatasetError, match="sonar-mast3r import"):
        detect_layout(tmp_path / "x.oculus")


def test_ros_hook_without_reader(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "sonar_mast3r.io.ros", types.ModuleType("sonar_mast3r.io.ros"))
    (tmp_path / "x.db3").write_bytes(b"")
    with pytest.raises(RecordingError, match="read_recording"):
        load_dataset(tmp_path / "x.db3")


def test_ros_hook_passes_arguments(tmp_path, monkeypatch):
    fake = types.ModuleType("sonar_mast3r.io.ros")
    calls = []

    def read_recording(path, **kwargs):
        calls.append((path, kwargs))
        return "dataset"

    fake.read_recording = read_recording
    monkeypatch.setitem(sys.modules, "sonar_mast3r.io.ros", fake)
    (tmp_path / "x.mcap").write_bytes(b"")
    assert load_dataset(tmp_path / "x.mcap", stride=2) == "dataset"
    assert calls == [(tmp_path / "x.mcap", {"stride": 2})]
