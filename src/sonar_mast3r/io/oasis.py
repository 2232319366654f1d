"""Reader for the OASIS folder format (the public ``oasis_iros`` ``data/<scene>/`` layout).

Layout (see ``shared/data/oasis_tank/README.md``)::

    <folder>/sonar/*.png      cartesian Oculus fan images (+y_S on the right as stored)
    <folder>/son_poses.pkl    list of 4x4 nested lists: sonar-to-world T_WS, one per sonar PNG
    <folder>/color/*.png      colour frames (1600 x 1200 RGB for the tank recording)
    <folder>/cam_poses.pkl    list of 4x4 nested lists: camera-to-world, camera turned 90 deg
    <folder>/oasis.yaml       optional sidecar with parameters the folder does not store

Frame *k* of a pose list belongs to the *k*-th PNG in sorted file-name order.

Conversions done here:

* Sonar images are kept exactly as stored: uint8 gray (H, W), cartesian
  (``SonarGeometry(layout="cartesian", cartesian_mirrored=False)``). The driver wrote them
  mirrored and the reference code flips them on load and back before projecting, so the net
  reading of a stored image is "+y_S on the right" (dataset README, "Mirroring"; carving the
  tank both ways confirms it, see ``docs/acoustic.md``). Colour PNGs are reduced with
  Pillow's ``convert("L")`` as the reference loader does.
* Camera poses: the stored camera frame C is turned 90 deg about the optical axis relative to
  the image. With ``R = [[0,-1,0],[1,0,0],[0,0,1]]`` the reference uses the extrinsic
  ``T_C'W = R inv(T_WC)``, so the OpenCV image-aligned camera is ``T_WC' = T_WC inv(R)``
  (image +u = stored -y_C, image +v = stored +x_C, optical axis = stored +z_C).
* The folder stores no timestamps: frame k gets ``k / frame_rate_hz`` (10 Hz by default),
  recorded in ``dataset.metadata["timestamps"]``.
* The published reconstruction parameters go to ``dataset.metadata["oasis"]``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sonar_mast3r.errors import ConfigError, DatasetError, validation_problems, yaml_problem
from sonar_mast3r.io.camera import CameraFrame, PinholeCamera
from sonar_mast3r.io.dataset import AcousticPass, Calibration, Dataset, OpticalPass
from sonar_mast3r.io.images import parallel_map, read_gray, read_rgb
from sonar_mast3r.io.poses import validate_poses
from sonar_mast3r.io.safe_pickle import load_plain_pickle
from sonar_mast3r.io.sonar import SonarFrame, SonarGeometry

#: Rotation between the stored OASIS camera frame and the image-aligned (OpenCV) camera.
R_OASIS_CAMERA = np.array(
    [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

SIDECAR_NAME = "oasis.yaml"

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OasisSonarParams(_Strict):
    """Sonar parameters (upstream ``configs/base.yaml``: Oculus M3000d in its 1.2 MHz mode)."""

    min_range: float = Field(0.1, ge=0.0, description="metres")
    max_range: float = Field(2.0, gt=0.0, description="metres (operator setting)")
    n_beams: int = Field(512, gt=0)
    n_ranges: int = Field(398, gt=0, description="range bins = cartesian image height")
    azimuth_fov_deg: float = Field(130.0, gt=0.0, lt=360.0)
    elevation_aperture_deg: float = Field(20.0, gt=0.0, lt=180.0)
    cartesian_width: int | None = Field(722, gt=0, description="None: derive from the FOV")
    mirrored: bool = Field(
        False, description="stored columns grow against +y_S (the tank PNGs do not: +y_S right)"
    )
    frequency_hz: float = Field(1.2e6, gt=0.0)
    model: str = "Oculus M3000d"


class OasisCameraParams(_Strict):
    """Pinhole intrinsics of the colour frames (tank recording: 1600 x 1200, no distortion)."""

    width: int = Field(1600, gt=0)
    height: int = Field(1200, gt=0)
    fx: float = Field(1156.9824750354103, gt=0.0)
    fy: float = Field(1155.4371044641093, gt=0.0)
    cx: float = 796.1640630098557
    cy: float = 649.3927716881135


class OasisReconstructionParams(_Strict):
    """Published OASIS carving parameters (upstream ``configs/base.yaml`` + ``tank.yaml``)."""

    grid_origin: Vec3 = Field(default_factory=lambda: [-0.5, -1.2, -0.5])
    """World coordinates of the grid's minimum corner, metres."""
    grid_size: Vec3 = Field(default_factory=lambda: [2.4, 2.4, 1.3])
    """Grid extent, metres (shape = int(size / voxel + 1))."""
    sonar_downsample: int = Field(10, gt=0)
    voxel_size: float | None = Field(None, gt=0.0)
    """None: ``max_range / n_ranges * sonar_downsample``."""
    range_window: int = Field(20, gt=0)
    empty_ranges: int = Field(10, gt=0)
    occupancy_threshold: float = 1.0
    false_negative_rate: float = Field(0.5, ge=0.0, le=1.0)
    min_pose_delta: float = Field(0.01, ge=0.0, description="metres")


class OasisSidecar(_Strict):
    """Contents of the optional ``oasis.yaml`` sidecar; every key has the published default."""

    sonar: OasisSonarParams = Field(default_factory=OasisSonarParams)
    camera: OasisCameraParams = Field(default_factory=OasisCameraParams)
    reconstruction: OasisReconstructionParams = Field(default_factory=OasisReconstructionParams)
    frame_rate_hz: float = Field(10.0, gt=0.0, description="used to synthesize timestamps")

    def geometry(self) -> SonarGeometry:
        """The sonar geometry of the stored (cartesian, mirrored) images."""
        s = self.sonar
        return SonarGeometry(
            min_range=s.min_range,
            max_range=s.max_range,
            n_beams=s.n_beams,
            n_ranges=s.n_ranges,
            azimuth_fov=float(np.radians(s.azimuth_fov_deg)),
            elevation_aperture=float(np.radians(s.elevation_aperture_deg)),
            layout="cartesian",
            cartesian_width=s.cartesian_width,
            cartesian_mirrored=s.mirrored,
            frequency_hz=s.frequency_hz,
            model=s.model,
        )

    def pinhole(self) -> PinholeCamera:
        c = self.camera
        return PinholeCamera(c.width, c.height, c.fx, c.fy, c.cx, c.cy)

    def oasis_metadata(self) -> dict[str, Any]:
        """``dataset.metadata["oasis"]``: the reconstruction parameters, voxel size resolved."""
        r = self.reconstruction
        voxel = r.voxel_size
        if voxel is None:
            voxel = self.sonar.max_range / self.sonar.n_ranges * r.sonar_downsample
        return {
            "grid_origin": list(r.grid_origin),
            "grid_size": list(r.grid_size),
            "sonar_downsample": r.sonar_downsample,
            "voxel_size": float(voxel),
            "range_window": r.range_window,
            "empty_ranges": r.empty_ranges,
            "occupancy_threshold": r.occupancy_threshold,
            "false_negative_rate": r.false_negative_rate,
            "min_pose_delta": r.min_pose_delta,
        }


def load_sidecar(path: str | Path | None) -> OasisSidecar:
    """Read and validate an ``oasis.yaml`` sidecar; ``None`` gives the published defaults.

    Raises :class:`ConfigError` for a missing file, bad YAML, unknown keys or bad values.
    """
    if path is None:
        return OasisSidecar()
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: OASIS sidecar file not found")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(raw).__name__}")
    try:
        return OasisSidecar.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: invalid OASIS sidecar: {validation_problems(exc)}") from None


def is_oasis_folder(path: str | Path) -> bool:
    """True when ``path`` looks like an OASIS folder (holds ``son_poses.pkl``)."""
    return (Path(path) / "son_poses.pkl").is_file()


def read_oasis(
    path: str | Path,
    sidecar: str | Path | None = None,
    *,
    frames: slice | Sequence[int] | None = None,
    max_frames: int | None = None,
    load_camera: bool = True,
    progress: bool = False,
) -> Dataset:
    """Read an OASIS folder into a :class:`Dataset`.

    Args:
        path: the folder (with ``sonar/``, ``son_poses.pkl``, optional ``color/`` +
            ``cam_poses.pkl``).
        sidecar: an ``oasis.yaml`` overriding the published parameters; ``None`` uses
            ``<path>/oasis.yaml`` if present, else the defaults (:class:`OasisSidecar`).
        frames: which sonar frames to load (a slice or strictly increasing indices into the
            sorted file list); ``None`` = all. Each frame keeps its original ``index``.
        max_frames: load at most this many of the selected sonar frames.
        load_camera: read the colour frames (all of them; the tank folder has 4).
        progress: show a rich progress bar while decoding images.

    Returns:
        A dataset with ``acoustic`` (cartesian uint8 (398, 722) images as stored,
        ``T_WS`` poses), ``optical`` (uint8 RGB images, OpenCV ``T_WC`` poses, pinhole camera)
        and ``metadata["oasis"]`` (reconstruction parameters). Timestamps are synthesized.

    Raises:
        DatasetError: missing files, count mismatches (naming both files), unreadable or
            wrongly sized images; PoseError / UnsafePickleError for bad pose pickles;
            ConfigError for a bad sidecar or frame selection.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(root, "OASIS dataset folder not found")
    if sidecar is None and (root / SIDECAR_NAME).is_file():
        sidecar = root / SIDECAR_NAME
    cfg = load_sidecar(sidecar)
    geometry = cfg.geometry()
    rate = cfg.frame_rate_hz

    # --- sonar ---------------------------------------------------------------------------
    sonar_dir, son_pkl = root / "sonar", root / "son_poses.pkl"
    sonar_files = _list_pngs(sonar_dir)
    son_poses = _read_poses(son_pkl)
    if len(sonar_files) != len(son_poses):
        raise DatasetError(
            root,
            f"{len(sonar_files)} sonar images in {sonar_dir} but {len(son_poses)} poses in "
            f"{son_pkl}; frame k of the pose list must belong to the k-th image",
        )
    selected = _select(len(sonar_files), frames, max_frames)
    expected = geometry.image_shape()

    def load_sonar(i: int) -> np.ndarray:
        img = read_gray(sonar_files[i])
        if img.shape != expected:
            raise DatasetError(
                sonar_files[i],
                f"sonar image is {img.shape[1]}x{img.shape[0]} (WxH), expected "
                f"{expected[1]}x{expected[0]} for {geometry.n_ranges} range bins "
                f"(set sonar.n_ranges / sonar.cartesian_width in {SIDECAR_NAME})",
            )
        return img

    images = parallel_map(load_sonar, selected, progress=progress, description="sonar frames")
    sonar_frames = [
        SonarFrame(image=img, timestamp=i / rate, pose=son_poses[i], index=i)
        for i, img in zip(selected, images, strict=True)
    ]
    acoustic = AcousticPass(geometry=geometry, frames=sonar_frames)

    # --- camera --------------------------------------------------------------------------
    optical = None
    color_dir, cam_pkl = root / "color", root / "cam_poses.pkl"
    if load_camera and (color_dir.exists() or cam_pkl.exists()):
        if not cam_pkl.is_file():
            raise DatasetError(cam_pkl, f"missing: {color_dir} exists but its poses do not")
        cam_files = _list_pngs(color_dir)
        cam_poses = _read_poses(cam_pkl)
        if len(cam_files) != len(cam_poses):
            raise DatasetError(
                root,
                f"{len(cam_files)} colour images in {color_dir} but {len(cam_poses)} poses in "
                f"{cam_pkl}",
            )
        camera = cfg.pinhole()

        def load_color(f: Path) -> np.ndarray:
            img = read_rgb(f)
            if img.shape[:2] != (camera.height, camera.width):
                raise DatasetError(
                    f,
                    f"colour image is {img.shape[1]}x{img.shape[0]}, the intrinsics are for "
                    f"{camera.width}x{camera.height} (set camera.* in {SIDECAR_NAME})",
                )
            return img

        cam_images = parallel_map(load_color, cam_files, progress=progress, description="camera")
        cam_poses_cv = oasis_to_opencv_camera(cam_poses)
        cam_frames = [
            CameraFrame(image=img, timestamp=k / rate, pose=cam_poses_cv[k], index=k)
            for k, img in enumerate(cam_images)
        ]
        optical = OpticalPass(camera=camera, frames=cam_frames)

    metadata: dict[str, Any] = {
        "source": "oasis",
        "format": "oasis-folder",
        "sidecar": str(sidecar) if sidecar is not None else None,
        "timestamps": f"synthesized: frame index / {rate:g} Hz (the folder stores none)",
        "frame_rate_hz": rate,
        "sonar_frames_total": len(sonar_files),
        "oasis": cfg.oasis_metadata(),
    }
    return Dataset(
        root=root,
        name=root.name,
        acoustic=acoustic,
        optical=optical,
        calibration=Calibration(),
        ground_truth=None,
        metadata=metadata,
    )


def oasis_to_opencv_camera(T_WC: np.ndarray) -> np.ndarray:
    """Stored OASIS camera-to-world poses (..., 4, 4) -> OpenCV image-aligned ``T_WC'``.

    ``T_WC' = T_WC inv(R)`` with ``R`` = :data:`R_OASIS_CAMERA` (the reference builds the
    extrinsic ``R inv(T_WC)``).
    """
    return np.asarray(T_WC, dtype=np.float64) @ R_OASIS_CAMERA.T


def _list_pngs(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise DatasetError(folder, "image folder not found")
    files = sorted(
        p for p in folder.iterdir() if p.suffix.lower() == ".png" and not p.name.startswith(".")
    )
    if not files:
        raise DatasetError(folder, "no .png images in this folder")
    return files


def _read_poses(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(path, "pose file not found")
    raw = load_plain_pickle(path)
    if not isinstance(raw, list | tuple) or not raw:
        raise DatasetError(path, "expected a non-empty list of 4x4 poses")
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DatasetError(path, f"poses are not a regular list of 4x4 matrices: {exc}") from None
    return validate_poses(arr, path)


def _select(n: int, frames: slice | Sequence[int] | None, max_frames: int | None) -> list[int]:
    if frames is None:
        idx = list(range(n))
    elif isinstance(frames, slice):
        idx = list(range(n))[frames]
    else:
        idx = [int(i) for i in frames]
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise ConfigError(f"frame indices {bad[:5]} out of range [0, {n})")
    if any(b <= a for a, b in itertools.pairwise(idx)):
        raise ConfigError("frame selection must be strictly increasing (timestamps follow it)")
    if max_frames is not None:
        if max_frames < 0:
            raise ConfigError(f"max_frames must be >= 0, got {max_frames}")
        idx = idx[:max_frames]
    return idx
