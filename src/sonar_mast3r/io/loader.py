"""One entry point for every dataset layout: :func:`load_dataset` detects which reader to use.

Detection order:

1. a ROS recording: a file ending in ``.bag`` (ROS 1), ``.db3`` or ``.mcap`` (ROS 2), or a
   ROS 2 bag folder (``metadata.yaml`` next to ``*.db3`` / ``*.mcap`` files);
2. a native dataset folder: ``meta.json`` (see ``docs/dataset-format.md``);
3. an OASIS folder: ``son_poses.pkl`` (see :mod:`sonar_mast3r.io.oasis`).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Literal

from sonar_mast3r.errors import ConfigError, DatasetError, RecordingError
from sonar_mast3r.io.dataset import Dataset

DatasetKind = Literal["native", "oasis", "ros"]

ROS_SUFFIXES = (".bag", ".db3", ".mcap")
NATIVE_META = "meta.json"
OASIS_MARKER = "son_poses.pkl"


def detect_layout(path: str | Path) -> DatasetKind:
    """Which reader handles ``path``: ``"native"``, ``"oasis"`` or ``"ros"``.

    Raises :class:`DatasetError` when the path does not exist or matches no known layout.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "dataset path does not exist")
    if path.is_file():
        if path.suffix.lower() in ROS_SUFFIXES:
            return "ros"
        if path.name == NATIVE_META:
            return "native"
        if path.suffix.lower() == ".oculus":
            raise DatasetError(
                path,
                "an Oculus log has no poses: convert it with `sonar-mast3r import LOG "
                "--trajectory POSES.tum --out DIR`, then use DIR",
            )
        raise DatasetError(
            path,
            f"not a dataset: a file must be a ROS recording ({', '.join(ROS_SUFFIXES)}); "
            "otherwise pass the dataset folder",
        )
    if (path / NATIVE_META).is_file():
        return "native"
    if (path / OASIS_MARKER).is_file():
        return "oasis"
    # A rosbag2 folder; file-compressed bags store "<name>.db3.zstd" / "<name>.mcap.zstd".
    bag_files = (".db3", ".mcap", ".db3.zstd", ".mcap.zstd")
    if (path / "metadata.yaml").is_file() and any(
        p.name.lower().endswith(bag_files) for p in path.iterdir()
    ):
        return "ros"
    raise DatasetError(
        path,
        f"unknown dataset layout: expected {NATIVE_META} (native dataset), {OASIS_MARKER} "
        "(OASIS folder) or a ROS bag (.bag, .db3, .mcap, or a ROS 2 bag folder)",
    )


def load_dataset(path: str | Path, *, progress: bool = False, **kwargs: Any) -> Dataset:
    """Load any supported dataset, choosing the reader from the layout (:func:`detect_layout`).

    Args:
        path: dataset folder, its ``meta.json``, or a ROS recording.
        progress: show a rich progress bar while frames are read.
        **kwargs: passed to the reader: :func:`sonar_mast3r.io.native.read_native`,
            :func:`sonar_mast3r.io.oasis.read_oasis` (e.g. ``max_frames``, ``frames``,
            ``sidecar``, ``load_camera``) or ``sonar_mast3r.io.ros.read_recording``.
    """
    path = Path(path)
    kind = detect_layout(path)
    if kind == "native":
        from sonar_mast3r.io.native import read_native

        return read_native(path.parent if path.is_file() else path, progress=progress, **kwargs)
    if kind == "oasis":
        from sonar_mast3r.io.oasis import read_oasis

        return read_oasis(path, progress=progress, **kwargs)
    if not progress:
        return _read_ros(path, **kwargs)
    from rich.progress import Progress

    with Progress() as bar:
        task = bar.add_task("reading recording", total=None)
        return _read_ros(
            path,
            progress=lambda done, total: bar.update(task, completed=done, total=total),
            **kwargs,
        )


def reader_options(
    layout: DatasetKind,
    *,
    max_frames: int | None = None,
    camera: bool = True,
    sonar: bool = True,
) -> dict[str, Any]:
    """The reader keywords for ``layout`` that give the same selection in every layout.

    Args:
        layout: from :func:`detect_layout`.
        max_frames: read at most this many frames of each sensor (None: all). Native folders
            and OASIS sonar passes stop reading there; ROS recordings decode no more than N
            frames per sensor (every message is still scanned). OASIS camera frames (a few)
            are all read.
        camera: ``False`` leaves the camera frames out where the reader can skip them (OASIS
            and ROS); native datasets are read whole.
        sonar: ``False`` leaves the sonar frames out of ROS recordings and reads one of an
            OASIS sonar pass (its camera poses come with the folder, not the sonar).

    Raises :class:`ConfigError` for ``max_frames < 0``, or ``0`` on a ROS recording (its
    reader needs at least one frame per sensor; ``sonar-mast3r import SOURCE --list`` shows
    what a recording holds without decoding it).
    """
    kwargs: dict[str, Any] = {}
    if max_frames is not None:
        if max_frames < 0:
            raise ConfigError(f"max_frames must be >= 0, got {max_frames}")
        if layout == "ros" and max_frames == 0:
            raise ConfigError(
                "max_frames 0 is not supported for ROS recordings (the reader keeps at least "
                "one frame per sensor); `sonar-mast3r import SOURCE --list` lists a "
                "recording's topics without decoding them"
            )
        kwargs["max_frames"] = max_frames
    if not camera and layout == "oasis":
        kwargs["load_camera"] = False
    if not camera and layout == "ros":
        kwargs["skip_camera"] = True
    if not sonar and layout == "oasis":
        kwargs["max_frames"] = min(kwargs.get("max_frames", 1), 1)
    if not sonar and layout == "ros":
        kwargs["skip_sonar"] = True
    return kwargs


def _read_ros(path: Path, **kwargs: Any) -> Dataset:
    # The ROS importer lives in its own module (another engineer's stage); resolve it lazily
    # so that the base package works without it.
    try:
        module = importlib.import_module("sonar_mast3r.io.ros")
    except ModuleNotFoundError as exc:
        if exc.name != "sonar_mast3r.io.ros":
            raise
        module = None
    reader = getattr(module, "read_recording", None)
    if reader is None:
        raise RecordingError(
            f"{path}: ROS recordings are not supported yet by this installation "
            "(sonar_mast3r.io.ros.read_recording is missing)"
        )
    return reader(path, **kwargs)
