"""Fisheye rectification to a pinhole camera and resizing to the network input size.

Paper, section "Pair-wise Frame Processing": the fisheye images are rectified before MASt3R
(trained on pinhole images) and resized to 512x384, with the intrinsics ``K_i`` adjusted to match.
Rectification uses OpenCV's fisheye model (Kannala-Brandt, the same parameters as
:class:`~sonar_mast3r.io.camera.FisheyeCamera`) with ``cv2.fisheye.initUndistortRectifyMap`` and
``cv2.remap``; one remap does rectification and resizing at once. Integer pixel coordinates are
pixel centres (OpenCV convention) on both sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.io.camera import CameraModel, FisheyeCamera, PinholeCamera


class RectifyConfig(BaseModel):
    """Output size and field of view of the rectified pinhole images."""

    model_config = ConfigDict(extra="forbid")

    width: int = Field(512, gt=15, description="network input width (MASt3R: 512)")
    height: int = Field(384, gt=15, description="network input height (MASt3R: 384 for 4:3)")
    balance: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="cv2.fisheye new-camera balance: 0 keeps only valid pixels, 1 keeps all",
    )
    fov_scale: float = Field(
        1.0, gt=0.0, description="cv2.fisheye fov_scale (>1 zooms out: wider, smaller focal)"
    )

    def setup(self, camera: CameraModel) -> Rectifier:
        return Rectifier(camera, self)


@dataclass(frozen=True)
class RectifiedFrame:
    image: np.ndarray
    """uint8 RGB (height, width, 3) on the pinhole grid."""
    depth: np.ndarray | None = None
    """Optional ray-length depth resampled to the pinhole grid (nearest neighbour)."""


class Rectifier:
    """Precomputed remap from a camera (fisheye or pinhole) to the network pinhole camera."""

    def __init__(self, camera: CameraModel, config: RectifyConfig | None = None) -> None:
        self.source = camera
        self.config = config or RectifyConfig()
        W, H = self.config.width, self.config.height
        if isinstance(camera, FisheyeCamera):
            P = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                camera.K,
                camera.D,
                (camera.width, camera.height),
                np.eye(3),
                balance=self.config.balance,
                new_size=(W, H),
                fov_scale=self.config.fov_scale,
            )
            # Square pixels and a centred principal point for the network image. OpenCV scales
            # fx and fy to the new size separately; when the aspect ratios differ (a 16:9
            # sensor into 4:3) balance 0 needs the larger focal length (no pixel beyond the
            # source) and balance 1 the smaller one (all of the source); in between, a blend.
            b = self.config.balance
            f = float((1 - b) * max(P[0, 0], P[1, 1]) + b * min(P[0, 0], P[1, 1]))
            self.camera = PinholeCamera(W, H, f, f, (W - 1) / 2, (H - 1) / 2)
            self.map_x, self.map_y = cv2.fisheye.initUndistortRectifyMap(
                camera.K, camera.D, np.eye(3), self.camera.K, (W, H), cv2.CV_32FC1
            )
        elif isinstance(camera, PinholeCamera):
            self.camera = camera.scaled(W, H)
            u = (np.arange(W, dtype=np.float32) + 0.5) * (camera.width / W) - 0.5
            v = (np.arange(H, dtype=np.float32) + 0.5) * (camera.height / H) - 0.5
            self.map_x, self.map_y = np.meshgrid(u, v)
            self.map_x = np.ascontiguousarray(self.map_x, dtype=np.float32)
            self.map_y = np.ascontiguousarray(self.map_y, dtype=np.float32)
        else:
            raise DatasetError("<camera>", f"unsupported camera model {type(camera).__name__}")
        self._downscale = max(camera.width / W, camera.height / H)
        # output pixels whose source lies beyond the image (balance > 0): black, not smeared
        w0, h0 = camera.width - 0.5, camera.height - 0.5
        mx, my = self.map_x, self.map_y
        self._outside = (mx < -0.5) | (mx > w0) | (my < -0.5) | (my > h0)

    def image(self, img: np.ndarray) -> np.ndarray:
        """Rectify + resize a uint8 (H0, W0, 3) image -> (height, width, 3)."""
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3:
            got = img.shape if isinstance(img, np.ndarray) else type(img).__name__
            raise DatasetError(
                "<image>", f"expected an RGB image (H, W, 3) as a numpy array, got {got}"
            )
        if img.shape[:2] != (self.source.height, self.source.width):
            raise DatasetError(
                "<image>",
                f"image is {img.shape[1]}x{img.shape[0]}, camera model is "
                f"{self.source.width}x{self.source.height}",
            )
        if img.dtype != np.uint8:
            raise DatasetError(
                "<image>",
                f"image has dtype {img.dtype}, expected uint8 (0..255); convert first, e.g. "
                "(np.clip(img, 0, 1) * 255).astype(np.uint8) for a float image in [0, 1]",
            )
        src = img
        if self._downscale > 1.5:  # pre-blur against aliasing when shrinking a lot
            k = int(2 * round(self._downscale / 2) + 1)
            src = cv2.GaussianBlur(img, (k, k), 0.5 * self._downscale)
        out = cv2.remap(
            src, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        out[self._outside] = 0
        return out

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Resample a ray-length depth map (nearest; NaN stays NaN) to the pinhole grid.

        A rectified pixel looks along the same ray as its source point, so ray lengths carry over.
        """
        shape = (self.source.height, self.source.width)
        if not isinstance(depth, np.ndarray) or depth.shape != shape:
            got = depth.shape if isinstance(depth, np.ndarray) else type(depth).__name__
            raise DatasetError("<depth>", f"depth has shape {got}, camera model needs {shape}")
        return cv2.remap(
            depth.astype(np.float32),
            self.map_x,
            self.map_y,
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )

    def __call__(self, img: np.ndarray, depth: np.ndarray | None = None) -> RectifiedFrame:
        return RectifiedFrame(self.image(img), None if depth is None else self.depth(depth))
