"""The native sonar-mast3r dataset format (version 1): writer and validating reader.

The full specification is ``docs/dataset-format.md``; in short (paths relative to the folder)::

    meta.json                        format, version, units, conventions, calibration, metadata
    acoustic/poses.csv               index,t,T00..T23  (sonar-to-world T_WS, 3x4 row-major)
    acoustic/tables.npz              beam_angles (n_beams,) rad, ranges (n_ranges,) m
    acoustic/frames/000000.npz       image: uint8 | float32 in the geometry's layout
    optical/poses.csv                index,t,T00..T23  (camera-to-world T_WC, OpenCV camera)
    optical/images/000000.png        uint8 RGB (PNG, lossless; or .jpg)
    optical/depth/000000.npz         depth: float32 (H, W) metres along the ray, NaN = no surface
    gt/scene.ply                     scene mesh, world frame
    gt/objects.json                  ObjectTruth records; meshes in gt/objects/<name>.ply
    gt/occupancy_<mm>mm.npz          OccupancyGrid.save format
    gt/acoustic_poses.csv            true sonar poses (the frames carry the measured ones)
    gt/optical_poses.csv             true camera poses
    gt/floor_height.npz              xs (nx,), ys (ny,), height (ny, nx): true floor z = h(x, y)

File number k (``000000`` ...) is the k-th frame of the pass; ``index`` in the CSV keeps the
frame's own ``index``. Conventions: poses are sensor-to-world float64, ``p_world = T @ p``;
lengths in metres, angles in radians, times in seconds.

:func:`write_native` writes into a temporary folder next to the target and renames it into
place, so a crash never leaves half a dataset. :func:`read_native` checks every file (shapes,
dtypes, finite values, rigid poses, strictly increasing timestamps, version) and raises
:class:`~sonar_mast3r.errors.DatasetError` / :class:`~sonar_mast3r.errors.PoseError` naming
the file and the problem.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import re
import shutil
import tempfile
import threading
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sonar_mast3r.errors import ConfigError, DatasetError, validation_problems
from sonar_mast3r.io.atomic import _json_default, check_writable
from sonar_mast3r.io.camera import CameraFrame, CameraModel, FisheyeCamera, PinholeCamera
from sonar_mast3r.io.dataset import (
    AcousticPass,
    Calibration,
    Dataset,
    FloorHeightfield,
    GroundTruth,
    ObjectTruth,
    OpticalPass,
)
from sonar_mast3r.io.grid import OccupancyGrid
from sonar_mast3r.io.images import encode_image, parallel_map, read_rgb
from sonar_mast3r.io.poses import validate_pose, validate_poses, validate_timestamps
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry

FORMAT_NAME = "sonar-mast3r-dataset"
FORMAT_VERSION = 1
META_FILE = "meta.json"

POSE_COLUMNS = ("index", "t", *(f"T{r}{c}" for r in range(3) for c in range(4)))
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

UNITS = {
    "length": "m",
    "angle": "rad",
    "time": "s",
    "frequency": "Hz",
    "depth": "m along the pixel ray (NaN = no surface)",
}
CONVENTIONS = {
    "pose": "sensor-to-world 4x4 float64, p_world = T @ p_sensor",
    "camera_frame": "OpenCV: x right, y down, z forward; integer pixels = pixel centres",
    "sonar_frame": "x boresight, y across the fan (azimuth = atan2(y, x)), z across elevation",
    "sonar_polar": "rows = range bins (row 0 nearest), columns = beams (increasing azimuth)",
    "sonar_cartesian": "Oculus fan image, row 0 = far edge, head below the bottom centre",
}


# --------------------------------------------------------------------------------------------
# meta.json schema
# --------------------------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


Matrix4 = Annotated[
    list[Annotated[list[float], Field(min_length=4, max_length=4)]],
    Field(min_length=4, max_length=4),
]


class GeometryMeta(_Strict):
    """:class:`SonarGeometry` fields (radians, metres); tables live in ``acoustic/tables.npz``."""

    min_range: float = Field(ge=0.0)
    max_range: float = Field(gt=0.0)
    n_beams: int = Field(gt=0)
    n_ranges: int = Field(gt=0)
    azimuth_fov: float = Field(gt=0.0)
    elevation_aperture: float = Field(gt=0.0)
    layout: Literal["polar", "cartesian"]
    cartesian_width: int | None = Field(default=None, gt=0)
    cartesian_mirrored: bool = False
    frequency_hz: float | None = Field(default=None, gt=0.0)
    """``None`` (JSON null): the recording did not say."""
    model: str = ""
    explicit_tables: bool = False
    """True: the tables are the geometry's own ``beam_angles_table`` / ``ranges_table``."""


class AcousticMeta(_Strict):
    geometry: GeometryMeta
    n_frames: int = Field(ge=0)
    image_dtype: Literal["uint8", "float32"] = "uint8"


class PinholeMeta(_Strict):
    model: Literal["pinhole"] = "pinhole"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0.0)
    fy: float = Field(gt=0.0)
    cx: float
    cy: float


class FisheyeMeta(PinholeMeta):
    model: Literal["fisheye"] = "fisheye"  # type: ignore[assignment]
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0


class OpticalMeta(_Strict):
    camera: Annotated[PinholeMeta | FisheyeMeta, Field(discriminator="model")]
    n_frames: int = Field(ge=0)
    image_format: Literal["png", "jpg"] = "png"
    depth_frames: list[int] = Field(default_factory=list)
    """Positions k of the frames that have ``optical/depth/<k>.npz``."""


class CalibrationMeta(_Strict):
    T_wrist_sonar: Matrix4 | None = None
    T_wrist_camera: Matrix4 | None = None


class GroundTruthMeta(_Strict):
    scene_mesh: str | None = None
    objects: str | None = None
    occupancy: str | None = None
    acoustic_poses: str | None = None
    optical_poses: str | None = None
    floor: str | None = None


class ObjectMeta(_Strict):
    name: str
    size: float = Field(gt=0.0)
    size_definition: Literal["obb_max_extent", "diameter"]
    center: Annotated[list[float], Field(min_length=3, max_length=3)]
    rotation: Annotated[
        list[Annotated[list[float], Field(min_length=3, max_length=3)]],
        Field(min_length=3, max_length=3),
    ]
    extents: Annotated[list[float], Field(min_length=3, max_length=3)]
    size_axis: int | None = Field(default=None, ge=0, le=2)
    mesh: str | None = None


class ObjectsFile(_Strict):
    objects: list[ObjectMeta]


class DatasetMeta(_Strict):
    """Schema of ``meta.json`` (version 1)."""

    format: Literal["sonar-mast3r-dataset"]
    version: Literal[1]
    name: str
    units: dict[str, str] = Field(default_factory=dict)
    conventions: dict[str, str] = Field(default_factory=dict)
    acoustic: AcousticMeta | None = None
    optical: OpticalMeta | None = None
    calibration: CalibrationMeta = Field(default_factory=CalibrationMeta)
    ground_truth: GroundTruthMeta | None = None
    metadata: dict[str, Any] = Field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------


def write_native(
    dataset: Dataset,
    path: str | Path,
    *,
    overwrite: bool = False,
    image_format: Literal["png", "jpg"] = "png",
    jpeg_quality: int = 95,
    compress_depth: bool = False,
    progress: bool = False,
) -> Path:
    """Write ``dataset`` as a native dataset folder at ``path`` (format version 1).

    What is written (see ``docs/dataset-format.md``):

    * ``dataset.acoustic``: geometry (+ beam/range tables), one ``.npz`` per frame holding
      ``image`` (uint8 or float32, shape ``geometry.image_shape()``; all frames one dtype),
      and ``acoustic/poses.csv`` with each frame's ``index``, ``timestamp`` and ``T_WS``.
    * ``dataset.optical``: camera model (pinhole or fisheye k1..k4), one PNG (lossless;
      ``image_format="jpg"`` for JPEG) per frame (uint8 RGB (H, W, 3)), ``optical/poses.csv``
      with ``T_WC`` (OpenCV camera), and ``optical/depth/<k>.npz`` for frames whose ``depth``
      is set (float32 (H, W), metres along the ray, NaN = no surface).
    * ``dataset.calibration`` extrinsics, ``dataset.metadata`` (any JSON-serialisable dict:
      NTU, seed, source, ...; numpy values are converted), ``dataset.name``.
    * ``dataset.ground_truth``: the scene mesh and object meshes are *copied* into ``gt/``
      (keeping their file suffix), objects to ``gt/objects.json``, the occupancy grid to
      ``gt/occupancy_<voxel mm>mm.npz``, true poses (``sonar_poses`` / ``camera_poses``) to
      ``gt/acoustic_poses.csv`` / ``gt/optical_poses.csv``.

    The input is validated first (rigid finite poses, strictly increasing timestamps per pass,
    image shapes and dtypes); nothing is written if it is invalid. The folder is assembled
    next to ``path`` and renamed into place, so readers never see half a dataset.

    Args:
        dataset: what to write (``dataset.root`` is ignored).
        path: the dataset folder to create.
        overwrite: replace an existing folder at ``path`` (only once the new one is complete).
        image_format: ``"png"`` (default, lossless) or ``"jpg"``.
        jpeg_quality: JPEG quality when ``image_format="jpg"``.
        compress_depth: zlib-compress the depth ``.npz`` files (about 3x smaller, but
            ~50 ms per 512x384 frame to write); off by default so writing stays fast.
        progress: show rich progress bars.

    Returns:
        ``path`` as a :class:`Path`. Raises :class:`DatasetError` (or :class:`PoseError`) for
        invalid input or an existing target without ``overwrite``.
    """
    target = check_target(path, overwrite)
    if image_format not in ("png", "jpg"):
        raise DatasetError(target, f"image_format must be 'png' or 'jpg', got {image_format!r}")
    target.parent.mkdir(parents=True, exist_ok=True)

    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": dataset.name,
        "units": UNITS,
        "conventions": CONVENTIONS,
        "acoustic": None,
        "optical": None,
        "calibration": _calibration_meta(dataset.calibration, target),
        "ground_truth": None,
        "metadata": _plain_json(dataset.metadata, target),
    }
    # Validate everything before touching the disk.
    if dataset.acoustic is not None:
        _check_acoustic(dataset.acoustic, target)
    if dataset.optical is not None:
        _check_optical(dataset.optical, target)

    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it private; a dataset is not
        if dataset.acoustic is not None:
            meta["acoustic"] = _write_acoustic(dataset.acoustic, tmp, progress)
        if dataset.optical is not None:
            meta["optical"] = _write_optical(
                dataset.optical, tmp, image_format, jpeg_quality, compress_depth, progress
            )
        if dataset.ground_truth is not None:
            meta["ground_truth"] = _write_ground_truth(dataset, tmp, target)
        # the writer must produce what the reader accepts
        _check_meta(DatasetMeta, meta, target, "dataset metadata")
        (tmp / META_FILE).write_text(
            json.dumps(meta, indent=2, default=_json_default) + "\n", encoding="utf-8"
        )
        _replace_dir(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def check_target(path: str | Path, overwrite: bool) -> Path:
    """``path`` if :func:`write_native` may write a dataset there, else a :class:`DatasetError`.

    Commands call it before their long work (reading, simulating), not only when writing.
    """
    target = Path(path)
    if target.exists() and not overwrite:
        raise DatasetError(
            target, "already exists (pass --overwrite, or overwrite=True, to replace it)"
        )
    if target.exists() and not (target / META_FILE).is_file() and not _is_empty_dir(target):
        raise DatasetError(target, "exists and is not a native dataset; refusing to replace it")
    check_writable(target, beside=True)  # the dataset is built in a temporary folder beside it
    return target


def _write_acoustic(ac: AcousticPass, root: Path, progress: bool) -> dict[str, Any]:
    g = ac.geometry
    d = root / "acoustic"
    (d / "frames").mkdir(parents=True)
    np.savez(
        d / "tables.npz",
        beam_angles=np.asarray(g.beam_angles(), dtype=np.float64),
        ranges=np.asarray(g.ranges(), dtype=np.float64),
    )
    _write_pose_csv(d / "poses.csv", ac.frames)

    def write(k: int) -> None:
        np.savez_compressed(d / "frames" / f"{k:06d}.npz", image=ac.frames[k].image)

    parallel_map(write, range(len(ac.frames)), progress=progress, description="sonar frames")
    dtype = str(ac.frames[0].image.dtype) if ac.frames else "uint8"
    return {
        "geometry": _geometry_meta(g),
        "n_frames": len(ac.frames),
        "image_dtype": dtype,
    }


def _write_optical(
    op: OpticalPass,
    root: Path,
    image_format: str,
    quality: int,
    compress_depth: bool,
    progress: bool,
) -> dict[str, Any]:
    d = root / "optical"
    (d / "images").mkdir(parents=True)
    depth_frames = [k for k, f in enumerate(op.frames) if f.depth is not None]
    if depth_frames:
        (d / "depth").mkdir()
    _write_pose_csv(d / "poses.csv", op.frames)

    def write(k: int) -> None:
        f = op.frames[k]
        (d / "images" / f"{k:06d}.{image_format}").write_bytes(
            encode_image(f.image, image_format, quality)
        )
        if f.depth is not None:
            save = np.savez_compressed if compress_depth else np.savez
            save(d / "depth" / f"{k:06d}.npz", depth=np.asarray(f.depth, dtype=np.float32))

    parallel_map(write, range(len(op.frames)), progress=progress, description="camera frames")
    return {
        "camera": _camera_meta(op.camera),
        "n_frames": len(op.frames),
        "image_format": image_format,
        "depth_frames": depth_frames,
    }


def _write_ground_truth(ds: Dataset, root: Path, target: Path) -> dict[str, Any]:
    gt = ds.ground_truth
    assert gt is not None
    d = root / "gt"
    d.mkdir()
    out: dict[str, Any] = {}
    if gt.scene_mesh_path is not None:
        src = Path(gt.scene_mesh_path)
        if not src.is_file():
            raise DatasetError(src, "ground-truth scene mesh not found")
        name = f"scene{src.suffix.lower() or '.ply'}"
        shutil.copyfile(src, d / name)
        out["scene_mesh"] = f"gt/{name}"
    if gt.objects:
        records = []
        names: set[str] = set()
        for obj in gt.objects:
            _check_object(obj, target)
            if obj.name in names:
                raise DatasetError(target, f"duplicate ground-truth object name {obj.name!r}")
            names.add(obj.name)
            rec: dict[str, Any] = {
                "name": obj.name,
                "size": float(obj.size),
                "size_definition": obj.size_definition,
                "center": np.asarray(obj.center, dtype=np.float64).tolist(),
                "rotation": np.asarray(obj.rotation, dtype=np.float64).tolist(),
                "extents": np.asarray(obj.extents, dtype=np.float64).tolist(),
                "size_axis": obj.size_axis,
                "mesh": None,
            }
            if obj.mesh_path is not None:
                src = Path(obj.mesh_path)
                if not src.is_file():
                    raise DatasetError(src, f"mesh of ground-truth object {obj.name!r} not found")
                (d / "objects").mkdir(exist_ok=True)
                rel = f"gt/objects/{obj.name}{src.suffix.lower() or '.ply'}"
                shutil.copyfile(src, root / rel)
                rec["mesh"] = rel
            records.append(rec)
        (d / "objects.json").write_text(json.dumps({"objects": records}, indent=2) + "\n")
        out["objects"] = "gt/objects.json"
    if gt.occupancy is not None:
        mm = round(float(gt.occupancy.voxel_size) * 1000, 3)
        name = f"occupancy_{mm:g}mm.npz"
        gt.occupancy.save(d / name)
        out["occupancy"] = f"gt/{name}"
    if gt.floor is not None:
        fl = _check_floor(gt.floor, target)
        np.savez(d / "floor_height.npz", xs=fl.xs, ys=fl.ys, height=fl.height)
        out["floor"] = "gt/floor_height.npz"
    for attr, pass_, key in (
        ("sonar_poses", ds.acoustic, "acoustic_poses"),
        ("camera_poses", ds.optical, "optical_poses"),
    ):
        poses = getattr(gt, attr, None)
        if poses is None:
            continue
        file = f"gt/{key}.csv"
        if pass_ is None or len(poses) != len(pass_.frames):
            n = "no" if pass_ is None else len(pass_.frames)
            raise DatasetError(target, f"ground_truth.{attr} has {len(poses)} poses for {n} frames")
        poses = validate_poses(np.asarray(poses, dtype=np.float64), f"ground_truth.{attr}")
        _write_pose_rows(
            root / file,
            np.array([f.index for f in pass_.frames]),
            np.array([f.timestamp for f in pass_.frames], dtype=np.float64),
            poses,
        )
        out[key] = file
    return out


def _check_unique_indices(idx: np.ndarray, path: Path) -> None:
    # outputs are named and keyed by frame index (frames.jsonl, depth_<index>.png)
    values, counts = np.unique(idx, return_counts=True)
    if (counts > 1).any():
        k = int(np.argmax(counts > 1))
        raise DatasetError(
            path,
            f"frame index {int(values[k])} is used by {int(counts[k])} frames; each "
            "frame of a pass needs its own index",
        )


def _write_pose_csv(path: Path, frames: Sequence[SonarFrame | CameraFrame]) -> None:
    idx = np.array([f.index for f in frames], dtype=np.int64)
    _check_unique_indices(idx, path)
    t = np.array([f.timestamp for f in frames], dtype=np.float64)
    poses = np.stack([f.pose for f in frames]) if frames else np.zeros((0, 4, 4))
    _write_pose_rows(path, idx, t, poses)


def _write_pose_rows(path: Path, idx: np.ndarray, t: np.ndarray, poses: np.ndarray) -> None:
    # repr() is the shortest string that reads back as the same float64.
    lines = [",".join(POSE_COLUMNS)]
    flat = poses[:, :3, :].reshape(len(poses), 12)
    for i, ti, row in zip(idx, t, flat, strict=True):
        lines.append(f"{int(i)},{float(ti)!r}," + ",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


def _geometry_meta(g: SonarGeometry) -> dict[str, Any]:
    return {
        "min_range": float(g.min_range),
        "max_range": float(g.max_range),
        "n_beams": int(g.n_beams),
        "n_ranges": int(g.n_ranges),
        "azimuth_fov": float(g.azimuth_fov),
        "elevation_aperture": float(g.elevation_aperture),
        "layout": g.layout,
        "cartesian_width": None if g.cartesian_width is None else int(g.cartesian_width),
        "cartesian_mirrored": bool(g.cartesian_mirrored),
        "frequency_hz": None if g.frequency_hz is None else float(g.frequency_hz),
        "model": g.model,
        "explicit_tables": g.beam_angles_table is not None or g.ranges_table is not None,
    }


def _camera_meta(cam: CameraModel) -> dict[str, Any]:
    base = {
        "model": cam.model,
        "width": int(cam.width),
        "height": int(cam.height),
        "fx": float(cam.fx),
        "fy": float(cam.fy),
        "cx": float(cam.cx),
        "cy": float(cam.cy),
    }
    if isinstance(cam, FisheyeCamera):
        base.update({f"k{i + 1}": float(v) for i, v in enumerate(cam.k)})
    return base


def _calibration_meta(calib: Calibration, target: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ("T_wrist_sonar", "T_wrist_camera"):
        T = getattr(calib, key)
        out[key] = None if T is None else validate_pose(T, target, f"calibration.{key}").tolist()
    return out


def _plain_json(obj: Any, target: Path) -> Any:
    try:
        text = json.dumps(obj, default=_json_default)
    except (TypeError, ValueError) as exc:
        raise DatasetError(target, f"metadata is not JSON-serialisable: {exc}") from None
    return json.loads(text)


# --------------------------------------------------------------------------------------------
# checks shared by writer and reader
# --------------------------------------------------------------------------------------------


def _check_sonar_image(img: np.ndarray, shape: tuple[int, int], dtype: str, src: Any) -> None:
    if not isinstance(img, np.ndarray):
        raise DatasetError(src, f"sonar image is a {type(img).__name__}, not a numpy array")
    if img.shape != shape:
        raise DatasetError(src, f"sonar image has shape {img.shape}, expected {shape}")
    if str(img.dtype) != dtype:
        raise DatasetError(src, f"sonar image has dtype {img.dtype}, expected {dtype}")
    if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
        raise DatasetError(src, "sonar image contains NaN or infinite values")


def _check_camera_image(img: np.ndarray, cam: CameraModel, src: Any) -> None:
    shape = (cam.height, cam.width, 3)
    if not isinstance(img, np.ndarray) or img.shape != shape or img.dtype != np.uint8:
        got = (img.shape, img.dtype) if isinstance(img, np.ndarray) else type(img).__name__
        raise DatasetError(src, f"camera image is {got}, expected uint8 {shape}")


def _check_depth(depth: np.ndarray, cam: CameraModel, src: Any) -> None:
    shape = (cam.height, cam.width)
    if not isinstance(depth, np.ndarray) or depth.shape != shape:
        got = depth.shape if isinstance(depth, np.ndarray) else type(depth).__name__
        raise DatasetError(src, f"depth has shape {got}, expected {shape}")
    if depth.dtype.kind != "f":
        raise DatasetError(src, f"depth has dtype {depth.dtype}, expected float32")
    finite = depth[~np.isnan(depth)]
    if not np.all(np.isfinite(finite)) or (finite.size and finite.min() < 0):
        raise DatasetError(src, "depth must be >= 0 metres or NaN (no infinite or negative values)")


def _check_acoustic(ac: AcousticPass, target: Path) -> None:
    g = ac.geometry
    _check_meta(GeometryMeta, _geometry_meta(g), target, "sonar geometry")
    shape = g.image_shape()
    _check_tables(g.beam_angles(), g.ranges(), g, target / "acoustic")
    dtype = str(ac.frames[0].image.dtype) if ac.frames else "uint8"
    if dtype not in ("uint8", "float32"):
        raise DatasetError(target, f"sonar images must be uint8 or float32, got {dtype}")
    for k, f in enumerate(ac.frames):
        _check_sonar_image(f.image, shape, dtype, f"{target} (acoustic frame {k})")
        validate_pose(f.pose, target, f"acoustic frame {k} pose")
    validate_timestamps(ac.timestamps(), f"{target} (acoustic timestamps)")


def _check_optical(op: OpticalPass, target: Path) -> None:
    meta = _camera_meta(op.camera)
    _check_meta(FisheyeMeta if meta["model"] == "fisheye" else PinholeMeta, meta, target, "camera")
    for k, f in enumerate(op.frames):
        src = f"{target} (optical frame {k})"
        _check_camera_image(f.image, op.camera, src)
        validate_pose(f.pose, target, f"optical frame {k} pose")
        if f.depth is not None:
            _check_depth(f.depth, op.camera, src)
    validate_timestamps(op.timestamps(), f"{target} (optical timestamps)")


def _check_tables(beams: np.ndarray, ranges: np.ndarray, g: SonarGeometry, src: Any) -> None:
    for name, arr, n in (("beam_angles", beams, g.n_beams), ("ranges", ranges, g.n_ranges)):
        if arr.shape != (n,):
            raise DatasetError(src, f"{name} table has shape {arr.shape}, expected ({n},)")
        if not np.all(np.isfinite(arr)):
            raise DatasetError(src, f"{name} table contains NaN or infinite values")
        if n > 1 and not np.all(np.diff(arr) > 0):
            raise DatasetError(src, f"{name} table is not strictly increasing")


def _check_object(obj: ObjectTruth, src: Any) -> None:
    if not _NAME_RE.match(obj.name or ""):
        raise DatasetError(
            src, f"object name {obj.name!r} must be a plain file name [A-Za-z0-9_.-]"
        )
    obj.check(src)


# --------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------


def is_native_folder(path: str | Path) -> bool:
    """True when ``path`` holds a ``meta.json`` (it may still be invalid)."""
    return (Path(path) / META_FILE).is_file()


def read_meta(path: str | Path) -> DatasetMeta:
    """Read and validate ``meta.json`` of a native dataset (format name and version first)."""
    root = Path(path)
    mfile = root / META_FILE
    if not root.is_dir():
        raise DatasetError(root, "dataset folder not found")
    if not mfile.is_file():
        raise DatasetError(mfile, "missing: not a native sonar-mast3r dataset")
    try:
        raw = json.loads(mfile.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(mfile, f"not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise DatasetError(mfile, "top level must be a JSON object")
    if raw.get("format") != FORMAT_NAME:
        raise DatasetError(mfile, f"'format' is {raw.get('format')!r}, expected {FORMAT_NAME!r}")
    if raw.get("version") != FORMAT_VERSION:
        raise DatasetError(
            mfile,
            f"unsupported format version {raw.get('version')!r} (this reader knows version "
            f"{FORMAT_VERSION}; upgrade sonar-mast3r to read newer datasets)",
        )
    try:
        return DatasetMeta.model_validate(raw)
    except ValidationError as exc:
        raise DatasetError(mfile, f"invalid metadata: {validation_problems(exc)}") from None


def read_native(
    path: str | Path, *, max_frames: int | None = None, progress: bool = False
) -> Dataset:
    """Read and validate a native dataset folder written by :func:`write_native`.

    Every file is checked: ``meta.json`` (format, version, schema), pose CSVs (header, row
    count = ``n_frames``, integer indices, finite rigid poses, strictly increasing
    timestamps), beam/range tables (shape, finite, increasing), every frame file (present,
    readable, shape and dtype; sonar float images finite; depth >= 0 or NaN), ground-truth
    files (present; objects schema and orthonormal rotations; occupancy via
    :meth:`OccupancyGrid.load`). Meshes are checked for presence only; they are not parsed.

    ``max_frames`` loads only the first N frames of each pass (pose files and ground-truth
    poses are still checked completely, then cut to match).

    Returns a :class:`Dataset` whose ``root`` is ``path``; ground-truth mesh paths point into
    the folder. Raises :class:`DatasetError` / :class:`PoseError` naming the file and problem.
    """
    root = Path(path)
    if max_frames is not None and max_frames < 0:
        raise ConfigError(f"max_frames must be >= 0, got {max_frames}")
    meta = read_meta(root)
    acoustic = optical = None
    if meta.acoustic is not None:
        acoustic = _read_acoustic(root, meta.acoustic, progress, max_frames)
    if meta.optical is not None:
        optical = _read_optical(root, meta.optical, progress, max_frames)
    calib = Calibration(
        **{
            key: None
            if getattr(meta.calibration, key) is None
            else validate_pose(getattr(meta.calibration, key), root / META_FILE, key)
            for key in ("T_wrist_sonar", "T_wrist_camera")
        }
    )
    gt = (
        _read_ground_truth(root, meta, acoustic, optical) if meta.ground_truth is not None else None
    )
    metadata = dict(meta.metadata)
    return Dataset(
        root=root,
        name=meta.name,
        acoustic=acoustic,
        optical=optical,
        calibration=calib,
        ground_truth=gt,
        metadata=metadata,
    )


def _read_acoustic(
    root: Path, m: AcousticMeta, progress: bool, max_frames: int | None
) -> AcousticPass:
    d = root / "acoustic"
    gm = m.geometry
    tables_file = d / "tables.npz"
    tables = _load_npz(tables_file, ("beam_angles", "ranges"))
    base = SonarGeometry(
        min_range=gm.min_range,
        max_range=gm.max_range,
        n_beams=gm.n_beams,
        n_ranges=gm.n_ranges,
        azimuth_fov=gm.azimuth_fov,
        elevation_aperture=gm.elevation_aperture,
        layout=gm.layout,
        cartesian_width=gm.cartesian_width,
        cartesian_mirrored=gm.cartesian_mirrored,
        frequency_hz=gm.frequency_hz,
        model=gm.model,
    )
    beams, ranges = (_numbers(tables[k], tables_file, k) for k in ("beam_angles", "ranges"))
    _check_tables(beams, ranges, base, tables_file)
    geometry = (
        dataclasses.replace(base, beam_angles_table=beams, ranges_table=ranges)
        if gm.explicit_tables
        else base
    )
    idx, t, poses = read_pose_csv(d / "poses.csv", m.n_frames)
    shape = geometry.image_shape()

    def load(k: int) -> np.ndarray:
        f = d / "frames" / f"{k:06d}.npz"
        img = _load_npz(f, ("image",))["image"]
        _check_sonar_image(img, shape, m.image_dtype, f)
        return img

    n = m.n_frames if max_frames is None else min(max_frames, m.n_frames)
    images = parallel_map(load, range(n), progress=progress, description="sonar frames")
    frames = [
        SonarFrame(image=img, timestamp=float(t[k]), pose=poses[k], index=int(idx[k]))
        for k, img in enumerate(images)
    ]
    return AcousticPass(geometry=geometry, frames=frames)


def _read_optical(
    root: Path, m: OpticalMeta, progress: bool, max_frames: int | None
) -> OpticalPass:
    d = root / "optical"
    c = m.camera
    camera: CameraModel
    if isinstance(c, FisheyeMeta):
        camera = FisheyeCamera(c.width, c.height, c.fx, c.fy, c.cx, c.cy, (c.k1, c.k2, c.k3, c.k4))
    else:
        camera = PinholeCamera(c.width, c.height, c.fx, c.fy, c.cx, c.cy)
    idx, t, poses = read_pose_csv(d / "poses.csv", m.n_frames)
    bad = [k for k in m.depth_frames if not 0 <= k < m.n_frames]
    if bad or len(set(m.depth_frames)) != len(m.depth_frames):
        raise DatasetError(root / META_FILE, f"optical.depth_frames has invalid entries {bad}")
    with_depth = set(m.depth_frames)

    def load(k: int) -> tuple[np.ndarray, np.ndarray | None]:
        f = d / "images" / f"{k:06d}.{m.image_format}"
        img = read_rgb(f)
        _check_camera_image(img, camera, f)
        depth = None
        if k in with_depth:
            df = d / "depth" / f"{k:06d}.npz"
            depth = _load_npz(df, ("depth",))["depth"]
            _check_depth(depth, camera, df)
            depth = depth.astype(np.float32, copy=False)
        return img, depth

    n = m.n_frames if max_frames is None else min(max_frames, m.n_frames)
    loaded = parallel_map(load, range(n), progress=progress, description="camera frames")
    frames = [
        CameraFrame(image=img, timestamp=float(t[k]), pose=poses[k], index=int(idx[k]), depth=dep)
        for k, (img, dep) in enumerate(loaded)
    ]
    return OpticalPass(camera=camera, frames=frames)


def _read_ground_truth(
    root: Path, meta: DatasetMeta, acoustic: AcousticPass | None, optical: OpticalPass | None
) -> GroundTruth:
    m = meta.ground_truth
    assert m is not None
    kwargs: dict[str, Any] = {}
    if m.scene_mesh is not None:
        kwargs["scene_mesh_path"] = _existing(root, m.scene_mesh)
    if m.objects is not None:
        kwargs["objects"] = _read_objects(root, _existing(root, m.objects))
    if m.occupancy is not None:
        kwargs["occupancy"] = OccupancyGrid.load(_existing(root, m.occupancy))
    if m.floor is not None:
        path = _existing(root, m.floor)
        try:  # also a truncated or corrupt archive (zipfile.BadZipFile, zlib.error, EOFError)
            raw = _load_npz(path, ("xs", "ys", "height"))
        except DatasetError as e:
            raise DatasetError(
                path, f"not a floor heightfield (xs, ys, height): {e.problem}"
            ) from None
        arrays = {k: _numbers(v, path, k) for k, v in raw.items()}
        kwargs["floor"] = _check_floor(FloorHeightfield(**arrays), path)
    gt_fields = {f.name for f in dataclasses.fields(GroundTruth)}
    for key, attr, pass_, pmeta in (
        ("acoustic_poses", "sonar_poses", acoustic, meta.acoustic),
        ("optical_poses", "camera_poses", optical, meta.optical),
    ):
        rel = getattr(m, key)
        if rel is None:
            continue
        if pass_ is None or pmeta is None:
            raise DatasetError(root / META_FILE, f"ground_truth.{key} given without that pass")
        _, _, poses = read_pose_csv(_existing(root, rel), pmeta.n_frames)
        poses = poses[: len(pass_.frames)]
        if attr in gt_fields:  # older GroundTruth without true poses: skip them
            kwargs[attr] = poses
    return GroundTruth(**kwargs)


def _check_floor(fl: FloorHeightfield, where: Path) -> FloorHeightfield:
    """A floor heightfield as float64 arrays, or a :class:`DatasetError` naming the problem."""
    xs, ys, h = (np.asarray(a, dtype=np.float64) for a in (fl.xs, fl.ys, fl.height))
    for name, a in (("xs", xs), ("ys", ys)):
        if a.ndim != 1 or a.size < 2 or not np.all(np.isfinite(a)):
            raise DatasetError(where, f"floor heightfield: {name} must be >= 2 finite values")
        step = np.diff(a)
        if not (np.all(step > 0) and np.allclose(step, step[0], rtol=1e-6, atol=1e-12)):
            raise DatasetError(where, f"floor heightfield: {name} must be evenly increasing")
    if h.shape != (ys.size, xs.size) or not np.all(np.isfinite(h)):
        raise DatasetError(
            where,
            f"floor heightfield: height must be finite with shape (len(ys), len(xs)) = "
            f"{(ys.size, xs.size)}, got {h.shape}",
        )
    return FloorHeightfield(xs, ys, h)


def _read_objects(root: Path, path: Path) -> list[ObjectTruth]:
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        spec = ObjectsFile.model_validate(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"not valid JSON: {exc}") from None
    except ValidationError as exc:
        raise DatasetError(path, f"invalid objects file: {validation_problems(exc)}") from None
    out = []
    for o in spec.objects:
        obj = ObjectTruth(
            name=o.name,
            size=o.size,
            size_definition=o.size_definition,
            center=np.asarray(o.center, dtype=np.float64),
            rotation=np.asarray(o.rotation, dtype=np.float64),
            extents=np.asarray(o.extents, dtype=np.float64),
            size_axis=o.size_axis,
            mesh_path=_existing(root, o.mesh) if o.mesh is not None else None,
        )
        _check_object(obj, path)
        out.append(obj)
    return out


def read_pose_csv(
    path: str | Path, n_expected: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a ``poses.csv`` (``index,t,T00..T23``): (indices (N,) int64, t (N,) float64 s,
    poses (N, 4, 4) float64), validating header, row count, rigid poses and timestamps."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "pose file not found")
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except UnicodeDecodeError:
        raise DatasetError(path, "not an ASCII CSV file") from None
    if not lines or lines[0].strip().split(",") != list(POSE_COLUMNS):
        raise DatasetError(path, f"header must be {','.join(POSE_COLUMNS)}")
    rows = [ln for ln in lines[1:] if ln.strip()]
    if n_expected is not None and len(rows) != n_expected:
        raise DatasetError(path, f"{len(rows)} pose rows, meta.json says {n_expected} frames")
    data = np.zeros((len(rows), len(POSE_COLUMNS)), dtype=np.float64)
    for r, line in enumerate(rows):
        cells = line.split(",")
        if len(cells) != len(POSE_COLUMNS):
            raise DatasetError(path, f"row {r + 1}: {len(cells)} columns, expected 14")
        try:
            data[r] = [float(c) for c in cells]
        except ValueError as exc:
            raise DatasetError(path, f"row {r + 1}: {exc}") from None
    idx_f = data[:, 0]
    if not np.all(np.isfinite(idx_f)) or not np.all(idx_f == np.round(idx_f)):
        raise DatasetError(path, "the 'index' column must hold integers")
    _check_unique_indices(idx_f.astype(np.int64), path)
    t = validate_timestamps(data[:, 1], path)
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = data[:, 2:].reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    for r in range(len(rows)):
        validate_pose(poses[r], path, f"pose of row {r + 1} (line {r + 2})")
    return idx_f.astype(np.int64), t, poses


# CPython before 3.11.8 and 3.12.1 (gh-106905): ast.parse in two threads at once may raise
# "SystemError: AST constructor recursion depth mismatch". numpy parses every .npy header
# with ast.literal_eval and frames are read by a thread pool (parallel_map), so the parse
# takes this lock; the inflating, the slow part, does not.
_NPY_PARSE_LOCK = threading.Lock()


def _load_npz(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of an ``.npz`` file (safe to call from several threads)."""
    if not path.is_file():
        raise DatasetError(path, "file not found")
    try:
        with zipfile.ZipFile(path) as zf:
            names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
            missing = [k for k in keys if k not in names]
            if missing:
                raise DatasetError(path, f"missing arrays {missing} (has {names})")
            out = {}
            for k in keys:
                raw = zf.read(f"{k}.npy")
                with _NPY_PARSE_LOCK:
                    out[k] = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
            return out
    except DatasetError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, zlib.error) as exc:
        raise DatasetError(
            path, f"cannot read npz archive (truncated or corrupt?): {exc}"
        ) from None


def _numbers(arr: np.ndarray, path: Path, name: str) -> np.ndarray:
    """``arr`` as float64; a :class:`DatasetError` if it holds no numbers (strings, say)."""
    if arr.dtype.kind not in "fiu":
        raise DatasetError(path, f"{name!r} must hold numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _existing(root: Path, rel: str) -> Path:
    p = Path(rel)
    if p.is_absolute() or ".." in p.parts:
        raise DatasetError(root / META_FILE, f"path {rel!r} must be relative inside the dataset")
    full = root / p
    if not full.is_file():
        raise DatasetError(full, "file listed in the dataset metadata is missing")
    return full


def _check_meta(model: type[BaseModel], meta: dict[str, Any], target: Path, what: str) -> None:
    """Validate ``meta`` against the reader's schema; a :class:`DatasetError` if it fails."""
    try:
        model.model_validate(meta)
    except ValidationError as exc:
        raise DatasetError(target, f"invalid {what}: {validation_problems(exc)}") from None


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _is_empty_dir(p: Path) -> bool:
    return p.is_dir() and not any(p.iterdir())


def _replace_dir(tmp: Path, target: Path) -> None:
    if not target.exists():
        os.replace(tmp, target)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
    old.rmdir()
    os.replace(target, old)
    try:
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.replace(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)
