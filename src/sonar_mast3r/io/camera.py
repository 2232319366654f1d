"""Camera models (pinhole; OpenCV fisheye / Kannala-Brandt) and camera frames.

Conventions:

* Camera frame: OpenCV, x right, y down, z forward (optical axis).
* Pixels: ``(u, v)`` = (column, row); integer coordinates are pixel *centres*
  (OpenCV convention), so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
* Poses: camera-to-world ``T_WC``.
* Rays from :meth:`rays` are unit vectors; depth along a ray is the distance ``||X||``.

All projection math is in torch so the same code runs on CPU and CUDA.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, replace

import numpy as np
import torch

from sonar_mast3r.errors import DatasetError

_NEWTON_ITERS = 20


def _check_intrinsics(cam: PinholeCamera | FisheyeCamera) -> None:
    """Refuse a camera whose size or intrinsics no image can have (once, at construction)."""
    name = type(cam).__name__
    for key in ("width", "height"):
        v = getattr(cam, key)
        try:
            n = operator.index(v)
        except TypeError:
            n = int(v) if isinstance(v, float) and v.is_integer() else None
        if n is None or n <= 0:
            raise DatasetError("<camera>", f"{name} {key} must be a positive integer, got {v!r}")
        object.__setattr__(cam, key, int(n))  # 640.0 -> 640: pixel grids need integers
    for key in ("fx", "fy", "cx", "cy"):
        v = getattr(cam, key)
        try:
            f = float(v)
        except (TypeError, ValueError):
            f = math.nan
        if not math.isfinite(f) or (key in ("fx", "fy") and f <= 0):
            want = "a positive, finite focal length in pixels" if key[0] == "f" else "finite"
            raise DatasetError("<camera>", f"{name} {key} must be {want}, got {v!r}")


@dataclass(frozen=True)
class PinholeCamera:
    """Ideal pinhole camera with intrinsics in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    model = "pinhole"

    def __post_init__(self) -> None:
        _check_intrinsics(self)

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def pixel_grid(self, device: torch.device | str = "cpu", dtype=torch.float32) -> torch.Tensor:
        """Pixel-centre coordinates (H, W, 2) as (u, v)."""
        return _pixel_grid(self.width, self.height, device, dtype)

    def normalized_from_pixels(self, uv: torch.Tensor) -> torch.Tensor:
        """(..., 2) pixels -> (..., 2) normalised image-plane coordinates (x/z, y/z)."""
        return torch.stack(((uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy), -1)

    def rays(self, device: torch.device | str = "cpu", dtype=torch.float32) -> torch.Tensor:
        """Unit ray directions through every pixel centre, (H, W, 3), camera frame."""
        return self.unproject(self.pixel_grid(device, dtype))

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        """(..., 2) pixels -> (..., 3) unit rays in the camera frame."""
        xy = self.normalized_from_pixels(uv)
        d = torch.cat((xy, torch.ones_like(xy[..., :1])), -1)
        return d / d.norm(dim=-1, keepdim=True)

    def project(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) camera points -> ((..., 2) pixels, (...,) valid: in front and in image)."""
        z = p[..., 2]
        zc = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
        u = self.fx * p[..., 0] / zc + self.cx
        v = self.fy * p[..., 1] / zc + self.cy
        uv = torch.stack((u, v), -1)
        return uv, (z > 0) & _in_image(uv, self.width, self.height)

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera for an image resized to ``width`` x ``height`` (pixel-centre aware)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )

    def cropped(self, left: int, top: int, width: int, height: int) -> PinholeCamera:
        """The same camera for the crop ``[top:top+height, left:left+width]``."""
        return replace(self, width=width, height=height, cx=self.cx - left, cy=self.cy - top)


@dataclass(frozen=True)
class FisheyeCamera:
    """OpenCV fisheye (Kannala-Brandt): ``theta_d = t (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8)``.

    ``theta`` is the angle between the ray and the optical axis (it may exceed 90 deg for a
    wide lens); the distorted radius ``theta_d`` is scaled by (fx, fy) and shifted by (cx, cy).
    Same parameters as ``cv2.fisheye``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    model = "fisheye"

    def __post_init__(self) -> None:
        _check_intrinsics(self)
        try:
            k = tuple(float(v) for v in self.k)
        except (TypeError, ValueError):
            k = ()
        if len(k) != 4 or not all(math.isfinite(v) for v in k):
            raise DatasetError(
                "<camera>", f"FisheyeCamera k must be 4 finite numbers (k1..k4), got {self.k!r}"
            )
        object.__setattr__(self, "k", k)

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def D(self) -> np.ndarray:
        """Distortion coefficients (4,) as OpenCV's fisheye module wants them."""
        return np.asarray(self.k, dtype=np.float64)

    def pixel_grid(self, device: torch.device | str = "cpu", dtype=torch.float32) -> torch.Tensor:
        """Pixel-centre coordinates (H, W, 2) as (u, v)."""
        return _pixel_grid(self.width, self.height, device, dtype)

    def _distort(self, theta: torch.Tensor) -> torch.Tensor:
        t2 = theta * theta
        k1, k2, k3, k4 = self.k
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _distort_derivative(self, theta: torch.Tensor) -> torch.Tensor:
        t2 = theta * theta
        k1, k2, k3, k4 = self.k
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def rays(self, device: torch.device | str = "cpu", dtype=torch.float32) -> torch.Tensor:
        """Unit ray directions through every pixel centre, (H, W, 3), camera frame."""
        return self.unproject(self.pixel_grid(device, dtype))

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        """(..., 2) pixels -> (..., 3) unit rays; inverts the polynomial by Newton's method."""
        mx = (uv[..., 0] - self.cx) / self.fx
        my = (uv[..., 1] - self.cy) / self.fy
        theta_d = torch.sqrt(mx * mx + my * my)
        theta = theta_d.clone()
        for _ in range(_NEWTON_ITERS):
            theta = theta - (self._distort(theta) - theta_d) / self._distort_derivative(theta)
            theta = theta.clamp(0.0, math.pi)
        scale = torch.where(theta_d > 1e-12, torch.sin(theta) / theta_d.clamp_min(1e-12), 1.0)
        return torch.stack((mx * scale, my * scale, torch.cos(theta)), -1)

    def project(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) camera-frame points -> ((..., 2) pixels, (...,) bool valid: in image)."""
        r = torch.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
        theta = torch.atan2(r, p[..., 2])
        theta_d = self._distort(theta)
        on_axis = 1.0 / p[..., 2].clamp_min(1e-12)
        scale = torch.where(r > 1e-12, theta_d / r.clamp_min(1e-12), on_axis)
        u = self.fx * p[..., 0] * scale + self.cx
        v = self.fy * p[..., 1] * scale + self.cy
        uv = torch.stack((u, v), -1)
        monotonic = self._distort_derivative(theta) > 0
        return uv, monotonic & _in_image(uv, self.width, self.height) & (p.norm(dim=-1) > 0)

    def scaled(self, width: int, height: int) -> FisheyeCamera:
        """The same camera for an image resized to ``width`` x ``height`` (pixel-centre aware)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )


CameraModel = PinholeCamera | FisheyeCamera


@dataclass(eq=False)
class CameraFrame:
    """One camera image with its time and camera-to-world pose."""

    image: np.ndarray
    """uint8 RGB (H, W, 3)."""
    timestamp: float
    """Seconds (same clock as the sonar frames)."""
    pose: np.ndarray
    """``T_WC`` float64 (4, 4), OpenCV camera frame to world."""
    index: int = 0
    depth: np.ndarray | None = None
    """Optional ground-truth depth (H, W) float32, metres along each ray; NaN = no surface."""


def _pixel_grid(width: int, height: int, device, dtype) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack((u, v), -1)


def _in_image(uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    return (
        (uv[..., 0] >= -0.5)
        & (uv[..., 0] < width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] < height - 0.5)
    )
