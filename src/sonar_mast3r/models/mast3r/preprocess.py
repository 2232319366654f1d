"""Image preparation for the 512 MASt3R model and the matching intrinsics
(spec-mast3r-model.md §3, spec-mast3r-slam.md §3).

1. 8-bit RGB (a float image in [0, 1] is truncated: ``uint8(255·x)``);
2. resize so the long side is 512 with Python ``round`` (half to even) per side: Lanczos
   when shrinking, bicubic otherwise (Pillow);
3. centre crop to multiples of 16 (a square becomes 4:3);
4. ``(x/255 − 0.5)/0.5`` -> (1, 3, H, W) in [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from PIL import Image, ImageOps

from sonar_mast3r.errors import ConfigError, DatasetError
from sonar_mast3r.io.camera import PinholeCamera

IntrinsicsConvention = Literal["exact", "reference"]


@dataclass(frozen=True)
class PreparedImage:
    """A network-ready image and how it was derived from the original.

    Attributes:
        img: (1, 3, H, W) float32 in [-1, 1].
        rgb: (H, W, 3) uint8, the cropped image before normalisation.
        true_shape: (H, W) of the network image.
        original_size: (W0, H0) of the input image.
        resized_size: (W1, H1) after the long-side resize, before the crop.
        crop_box: (left, top, right, bottom) in the resized image, right/bottom exclusive.
        camera: intrinsics of the network image, when the input camera was given.
    """

    img: torch.Tensor
    rgb: np.ndarray
    true_shape: tuple[int, int]
    original_size: tuple[int, int]
    resized_size: tuple[int, int]
    crop_box: tuple[int, int, int, int]
    camera: PinholeCamera | None = None


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB, EXIF orientation applied."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return np.asarray(ImageOps.exif_transpose(im).convert("RGB")).copy()
    except (OSError, ValueError) as exc:
        raise DatasetError(path, f"cannot read image ({exc})") from exc


def to_uint8_rgb(image: np.ndarray | Image.Image) -> np.ndarray:
    """(H, W[, 3]) uint8 or float in [0, 1] (or a PIL image) -> (H, W, 3) uint8 RGB."""
    if isinstance(image, Image.Image):
        return np.asarray(image.convert("RGB")).copy()
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {a.shape}")
    a = a[..., :3]
    if a.dtype == np.uint8:
        return a
    if np.issubdtype(a.dtype, np.floating):
        # MASt3R-SLAM truncates (no rounding) when turning [0, 1] floats into bytes.
        return (np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    raise ValueError(f"unsupported image dtype {a.dtype} (use uint8 or float in [0, 1])")


def resize_long_side(size_wh: tuple[int, int], long_side: int = 512) -> tuple[int, int]:
    """(W, H) after scaling the long side to ``long_side`` (Python round, half to even)."""
    S = max(size_wh)
    return tuple(round(d * long_side / S) for d in size_wh)  # type: ignore[return-value]


def crop_box_16(size_wh: tuple[int, int], square_ok: bool = False) -> tuple[int, int, int, int]:
    """Centre crop (left, top, right, bottom) to multiples of 16; a square -> 4:3 unless ok."""
    W, H = size_wh
    cx, cy = W // 2, H // 2
    hw, hh = 8 * ((2 * cx) // 16), 8 * ((2 * cy) // 16)
    if W == H and not square_ok:
        hh = 3 * hw // 4
    return (cx - hw, cy - hh, cx + hw, cy + hh)


def normalize(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 3, H, W) float32 in [-1, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).to(torch.float32) / 255.0
    return ((t - 0.5) / 0.5).unsqueeze(0)


def adjust_intrinsics(
    camera: PinholeCamera,
    resized_size: tuple[int, int],
    crop_box: tuple[int, int, int, int],
    convention: IntrinsicsConvention = "exact",
) -> PinholeCamera:
    """Intrinsics of the resized and cropped image.

    ``"exact"`` follows this package's pixel-centre convention and the actual crop offsets
    (:meth:`PinholeCamera.scaled` then :meth:`PinholeCamera.cropped`). ``"reference"``
    reproduces MASt3R-SLAM (spec-mast3r-slam.md §3.2): ``f' = f·s``, ``c' = c·s − (W1 − Wc)/2``
    without the half-pixel term; it differs from ``"exact"`` by up to ~0.5 px.
    """
    W1, H1 = resized_size
    left, top, right, bottom = crop_box
    Wc, Hc = right - left, bottom - top
    if convention == "exact":
        return camera.scaled(W1, H1).cropped(left, top, Wc, Hc)
    if convention == "reference":
        sx, sy = W1 / camera.width, H1 / camera.height
        return PinholeCamera(
            Wc,
            Hc,
            camera.fx * sx,
            camera.fy * sy,
            camera.cx * sx - (W1 - Wc) / 2,
            camera.cy * sy - (H1 - Hc) / 2,
        )
    raise ConfigError(f"unknown intrinsics convention {convention!r} (exact, reference)")


def prepare_image(
    image: np.ndarray | Image.Image,
    camera: PinholeCamera | None = None,
    long_side: int = 512,
    square_ok: bool = False,
    convention: IntrinsicsConvention = "exact",
) -> PreparedImage:
    """Resize, crop and normalise one image like the reference loader (spec §3).

    Args:
        image: (H, W, 3) uint8 or float in [0, 1] RGB, or a PIL image (already rectified
            to a pinhole model when ``camera`` is given).
        camera: its pinhole intrinsics (must be W0 x H0); returned adjusted.
        long_side: network long side (512 for the official model; multiple of 16).
        square_ok: keep square images square instead of cropping to 4:3.
        convention: intrinsics adjustment, see :func:`adjust_intrinsics`.
    """
    if long_side % 16:
        raise ConfigError(f"long_side must be a multiple of 16, got {long_side}")
    rgb = to_uint8_rgb(image)
    H0, W0 = rgb.shape[:2]
    if camera is not None and (camera.width, camera.height) != (W0, H0):
        raise ConfigError(
            f"camera intrinsics are for {camera.width}x{camera.height} but the image is "
            f"{W0}x{H0}; pass the camera of this image"
        )
    new = resize_long_side((W0, H0), long_side)
    pil = Image.fromarray(rgb)
    resample = Image.Resampling.LANCZOS if max(W0, H0) > long_side else Image.Resampling.BICUBIC
    pil = pil.resize(new, resample=resample)
    box = crop_box_16(new, square_ok)
    if box[2] - box[0] < 16 or box[3] - box[1] < 16:
        raise ConfigError(
            f"a {W0}x{H0} image resized to {new[0]}x{new[1]} leaves less than one 16-px patch "
            "in one direction; give a less elongated image"
        )
    cropped = np.asarray(pil.crop(box)).copy()
    cam = adjust_intrinsics(camera, new, box, convention) if camera is not None else None
    return PreparedImage(
        img=normalize(cropped),
        rgb=cropped,
        true_shape=(cropped.shape[0], cropped.shape[1]),
        original_size=(W0, H0),
        resized_size=new,
        crop_box=box,
        camera=cam,
    )
