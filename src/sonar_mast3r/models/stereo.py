"""Classical dense two-view backend: optical flow + known relative pose -> metric pointmaps.

A checkpoint-free :class:`~sonar_mast3r.models.base.PointmapModel` for CPU-only use, CI and
the demo (issue 5). For a pair (i, j) with known relative pose ``T_ij`` (the arm's
kinematics) and shared intrinsics ``K`` it

1. computes dense correspondences with OpenCV's DIS optical flow, forward (i -> j) and
   backward (j -> i), on downscaled images, guided by the pose (the second image is pre-warped
   by the homography of a plane at the typical standoff, see :func:`plane_homography`);
2. triangulates every pixel of i (and of j) with the known baseline (midpoint method), keeping
   the point on the pixel's own ray, so ``X_ii`` and ``X_ji`` are metric and ray-consistent;
3. scores each pixel with a confidence ``C = 1 + c_gain * w`` where ``w in [0, 1]`` is the
   product of forward-backward consistency, reprojection (epipolar) consistency, triangulation
   angle and texture SNR: ``C = 1`` (MASt3R's floor) means "no information";
4. returns fixed, deterministic dense descriptors ``D`` (multi-scale normalised patches, see
   :func:`dense_descriptors`) and descriptor confidences ``Q = q_max * w_tex`` (texture SNR).

Texture strength is absolute (gray levels per pixel, not relative to the image's contrast),
so when turbidity washes the texture out, ``C`` and ``Q`` fall to their floors instead of the
backend returning confident geometry triangulated from noise or a smooth veil.
Docs: ``docs/stereo.md``.

Conventions: camera frames OpenCV (x right, y down, z forward), integer pixel coordinates are
pixel centres, ``p_i = T_ij p_j``. Zero baseline (``|t_ij| < min_baseline``, e.g. a frame
paired with itself): no depth is observable, so ``X`` = pixel rays * ``fallback_depth`` and
``C = 1`` everywhere (``D``, ``Q`` stay valid: they are per image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from sonar_mast3r.errors import ConfigError, validation_problems, yaml_problem
from sonar_mast3r.models.base import EncodedImage, PairPrediction, PointmapModel
from sonar_mast3r.runtime import resolve_device

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
# Luma weights (ITU-R BT.601) for the grayscale image that flow and descriptors work on.
_LUMA = (0.299, 0.587, 0.114)


class StereoConfig(BaseModel):
    """Configuration of the classical stereo backend (defaults: ``configs/stereo.yaml``)."""

    model_config = ConfigDict(extra="forbid")

    flow_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """DIS optical-flow preset (OpenCV)."""
    flow_scale: float = Field(0.5, gt=0.0, le=1.0)
    """Flow and geometry are computed on images resized by this factor, then resized back."""
    flow_min_width: int = Field(256, ge=8)
    """...but never narrower than this (or the image)."""
    flow_upsample_width: int | None = Field(512, ge=8)
    """Images narrower than this are upsampled (bicubic) towards it for the flow, by at most
    ``flow_max_upscale``, and the geometry is averaged back (``None``: never). DIS's patches
    and pyramid are fixed in pixels, so on a 256 px image they span the objects' edges: 2x
    gave an 18 % smaller Chamfer distance on the turbidity benchmark (docs/stereo.md)."""
    flow_max_upscale: float = Field(2.0, ge=1.0)
    """Largest upsampling factor ``flow_upsample_width`` may ask for."""
    flow_finest_scale: int | None = Field(None, ge=0, le=4)
    """Finest pyramid level DIS refines to (0: the flow image's own resolution, 1: half of it;
    ``None``: the preset's, 1 for ``medium``)."""
    flow_smoothness: float | None = Field(5.0, gt=0.0)
    """Weight of DIS's variational refinement smoothness term (OpenCV's ``alpha``; ``None``:
    the preset's, 20 for ``medium``). Lower keeps depth edges sharper at object boundaries;
    5 measured better than 20 on the turbidity benchmark (docs/stereo.md)."""
    flow_prior_depth: float | None = Field(0.6, gt=0.0)
    """Depth [m] of the fronto-parallel plane whose homography pre-warps the second image
    before flow (typical standoff; ``None``: rotation only). Guides DIS through large,
    rotational and forward (scale-changing) motion; the result does not depend on it beyond
    that guidance."""
    flow_normalize: bool = True
    """Stretch each image's 1-99 percentile range to 0..255 before flow (helps faint texture)."""
    haze_sigma: float | None = Field(None, gt=0.0)
    """Local contrast normalisation of hazy flow images: Gaussian window sigma [full-res px]
    (``None``: off). Each pixel minus its local mean, over its local deviation, removes the
    backscatter veil's gradient and brings faint texture to full range (docs/stereo.md)."""
    haze_texture: tuple[float, float] = (0.006, 0.012)
    """Median local deviation of the gray image (0..1, same window) at and below which an
    image gets the full local normalisation, and at and above which it gets none (the
    percentile stretch); linear blend between. Clear tank water reads 0.01-0.04, C-F 0.003."""

    @field_validator("haze_texture")
    @classmethod
    def _rising(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= v[0] < v[1]:
            raise ValueError(f"haze_texture needs 0 <= full < none, got {v}")
        return v

    desc_scales: tuple[tuple[float, int], ...] = ((1.0, 1), (2.0, 2), (4.0, 4))
    """Descriptor scales as (Gaussian sigma [px], sampling dilation [px]); 8 dims per scale."""

    @field_validator("desc_scales")
    @classmethod
    def _scales(cls, v: tuple[tuple[float, int], ...]) -> tuple[tuple[float, int], ...]:
        if not v or any(not (sigma > 0 and r >= 1) for sigma, r in v):
            raise ValueError(f"desc_scales needs at least one (sigma > 0, dilation >= 1), got {v}")
        return v

    flow_sigma: float = Field(0.3, gt=0.0)
    """Flow error [px] assumed for a consistent match (DIS accuracy on good texture)."""
    rel_depth_ref: float = Field(0.02, gt=0.0)
    """Predicted relative depth error at which the precision weight is 1/2."""
    sigma_fb: float = Field(2.0, gt=0.0)
    """Forward-backward flow error [px] at which the outlier gate is exp(-1) (occlusions)."""
    sigma_reproj: float = Field(2.0, gt=0.0)
    """Reprojection (epipolar) error [px] at which the outlier gate is exp(-1) (wrong match)."""
    texture_ref: float = Field(2e-3, gt=0.0)
    """Texture strength [gray levels (0..1) per pixel] at which the texture weight is 1/2."""
    texture_window: float = Field(2.0, gt=0.0)
    """Gaussian sigma [px] of the structure-tensor window."""
    c_gain: float = Field(9.0, gt=0.0)
    """C = 1 + c_gain * w, so C lies in [1, 1 + c_gain]."""
    q_max: float = Field(10.0, gt=0.0)
    """Q = q_max * w_tex, so Q lies in [0, q_max]."""
    min_depth: float = Field(0.02, gt=0.0)
    """Triangulated depths [m] outside [min_depth, max_depth] are invalid (C = 1)."""
    max_depth: float = Field(10.0, gt=0.0)

    @model_validator(mode="after")
    def _depth_range(self) -> StereoConfig:
        if not self.min_depth < self.max_depth:
            raise ValueError(
                f"min_depth ({self.min_depth}) must be below max_depth ({self.max_depth})"
            )
        return self

    fallback_depth: float = Field(1.0, gt=0.0)
    """Depth [m] along the ray given to pixels with no valid triangulation (with C = 1)."""
    min_baseline: float = Field(1e-4, ge=0.0)
    """Baselines [m] below this count as zero (no depth observable)."""

    def setup(self, device: torch.device | str | None = "cpu") -> StereoModel:
        """Build the backend."""
        return StereoModel(self, device=device)

    @property
    def desc_dim(self) -> int:
        """Descriptor dimension d = 8 per scale."""
        return 8 * len(self.desc_scales)


def load_stereo_config(path: str | Path | None = None) -> StereoConfig:
    """Read a :class:`StereoConfig` from a YAML file (keys as the fields; missing = default).

    ``None`` reads the packaged ``stereo.yaml``; a value that is not a file but the name of a
    packaged preset (``stereo_fast``) reads ``sonar_mast3r/configs/<name>.yaml``.
    """
    path = default_config_path() if path is None else Path(path)
    preset = default_config_path().with_name(f"{path.name}.yaml")
    if not path.exists() and path.suffix == "" and path.parent == Path(".") and preset.is_file():
        path = preset
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read stereo config: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: stereo config must be a mapping of option: value")
    try:
        return StereoConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: invalid stereo config: {validation_problems(exc)}") from None


def default_config_path() -> Path:
    """The packaged preset ``sonar_mast3r/configs/stereo.yaml``."""
    return Path(__file__).resolve().parents[1] / "configs" / "stereo.yaml"


# --------------------------------------------------------------------------------------------
# Pure functions (torch, batched; any device)
# --------------------------------------------------------------------------------------------


def to_gray(img: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) image in [-1, 1] -> (B, H, W) float32 luma in [0, 1] (numpy, CPU)."""
    w = img.new_tensor(_LUMA)
    c = img.detach().clamp(-1, 1).add_(1).mul_(0.5).unbind(1)
    # Channels summed in order without a reduction kernel (a strided 3-term sum is slow).
    g = (c[0] * w[0]).add_(c[1] * w[1]).add_(c[2] * w[2])
    return np.ascontiguousarray(g.cpu().numpy(), dtype=np.float32)


def _dct3_ac() -> list[tuple[int, int]]:
    return [(k, m) for k in range(3) for m in range(3) if (k, m) != (0, 0)]


def _dct3_rows() -> np.ndarray:
    """Rows of the orthonormal 3-point DCT-II, (3, 3) float32."""
    n = np.arange(3)
    c = np.stack([np.cos(math.pi * (n + 0.5) * k / 3) for k in range(3)])
    return (c / np.linalg.norm(c, axis=1, keepdims=True)).astype(np.float32)


def _pyramid_level(sigma: float, r: int, max_level: int = 3) -> int:
    """Coarsest pyramid level where a scale (sigma, r) keeps an integer spacing and sigma >= 1."""
    lvl = 0
    while lvl < max_level and r % 2 ** (lvl + 1) == 0 and sigma / 2 ** (lvl + 1) >= 1.0:
        lvl += 1
    return lvl


def _ncc_planes(g: np.ndarray, sigma: float, r: int) -> list[np.ndarray]:
    """(h, w) image -> 8 planes: zero-mean 3x3 patch (spacing r, blur sigma) in DCT-AC terms."""
    border = cv2.BORDER_REFLECT_101
    c = _dct3_rows()
    g = cv2.GaussianBlur(g, (0, 0), sigma, borderType=border)
    taps = []
    for k in range(3):
        t = np.zeros(2 * r + 1, np.float32)
        t[::r] = c[k]
        taps.append(t)
    hx = [cv2.filter2D(g, -1, t[None, :], borderType=border) for t in taps]
    return [cv2.filter2D(hx[m], -1, taps[k][:, None], borderType=border) for k, m in _dct3_ac()]


def _norm(planes: list[np.ndarray]) -> np.ndarray:
    acc = planes[0] * planes[0]
    tmp = np.empty_like(acc)
    for p in planes[1:]:
        acc += np.multiply(p, p, out=tmp)
    return np.sqrt(acc, out=acc)


def _inv_sqrt_count(n: int) -> np.ndarray:
    """``[0, 1, 1/sqrt(2), ..., 1/sqrt(n)]`` (float32): the block rescaling by live count."""
    c = np.arange(n + 1, dtype=np.float32)
    return np.where(c > 0, 1.0 / np.sqrt(np.maximum(c, 1.0)), 0.0).astype(np.float32)


def dense_descriptors(
    gray: np.ndarray,
    scales: tuple[tuple[float, int], ...] = ((1.0, 1), (2.0, 2), (4.0, 4)),
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Fixed multi-scale normalised-patch descriptors, (H, W) gray -> (H, W, 8 * S), unit norm.

    For each scale ``(sigma, r)`` (full-resolution pixels) the image is Gaussian-blurred with
    ``sigma`` and sampled on a 3x3 grid with spacing ``r`` around the pixel; the 9 samples,
    minus their mean, are expressed in the 8 AC functions of the orthonormal 3x3 DCT-II (an
    isometry of the zero-mean subspace, computed as separable dilated filters) and normalised
    to unit length. The S blocks are concatenated and divided by sqrt(S), so ``<D_a, D_b>`` is
    the mean over scales of the zero-mean normalised cross-correlation (NCC) of the two sampled
    patches: invariant to local brightness and contrast, sharp at the fine scale and smooth at
    the coarse ones, which the coarse-to-fine descriptor refinement (spec-mast3r-slam section
    5.4) needs. Coarse scales are computed on an image pyramid (2x area downsampling, so
    ``(2, 2)`` is ``(1, 1)`` at half resolution) and upsampled bilinearly, which is cheaper and
    nearly identical because those blocks vary smoothly. Borders are reflected. A block with
    no contrast is zero (the others are rescaled to keep unit norm); a pixel with no contrast
    at any scale gets the constant unit vector. ``out``: optional C-contiguous (H, W, 8 * S)
    float32 array to write into (returned).
    """
    H, W = gray.shape
    pyramid = [np.ascontiguousarray(gray, dtype=np.float32)]
    blocks, count = [], None
    for sigma, r in scales:
        lvl = _pyramid_level(sigma, r)
        while len(pyramid) <= lvl:
            p = pyramid[-1]
            size = (max(1, (p.shape[1] + 1) // 2), max(1, (p.shape[0] + 1) // 2))
            pyramid.append(cv2.resize(p, size, interpolation=cv2.INTER_AREA))
        f = 2**lvl
        planes = _ncc_planes(pyramid[lvl], sigma / f, r // f)
        if lvl:
            planes = [cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR) for p in planes]
        n = _norm(planes)
        ok = n > 1e-6
        # 1 / n where the block has contrast, else 0 (no division by ~0).
        inv = np.divide(np.float32(1.0), n, out=np.zeros_like(n), where=ok)
        blocks.append((planes, inv))
        count = ok.astype(np.uint8) if count is None else count + ok
    total = _inv_sqrt_count(len(scales))[count]
    for planes, inv in blocks:
        scale = np.multiply(inv, total, out=inv)
        for p in planes:
            np.multiply(p, scale, out=p)
    if out is None:
        out = np.empty((H, W, 8 * len(scales)), np.float32)
    # One interleaving pass of all S * 8 planes into the (H, W, 8 S) layout.
    cv2.merge([p for planes, _ in blocks for p in planes], out)
    dead = count == 0
    if dead.any():
        out[dead] = np.float32(1.0 / math.sqrt(out.shape[-1]))
    return out


def texture_strength(gray: np.ndarray, window: float = 2.0) -> np.ndarray:
    """Square root of the structure tensor's smaller eigenvalue, (H, W) -> (H, W).

    Gradients (Scharr / 32: gray levels per pixel) of the image blurred with sigma 1, products
    averaged over a Gaussian window of sigma ``window``; the smaller eigenvalue is large only
    where texture pins a match in both directions (corners, blobs), not along a single edge.
    """
    border = cv2.BORDER_REFLECT_101
    g = cv2.GaussianBlur(gray, (0, 0), 1.0, borderType=border)
    gx = cv2.Scharr(g, cv2.CV_32F, 1, 0, scale=1 / 32, borderType=border)
    gy = cv2.Scharr(g, cv2.CV_32F, 0, 1, scale=1 / 32, borderType=border)
    a = cv2.GaussianBlur(gx * gx, (0, 0), window, borderType=border)
    b = cv2.GaussianBlur(gx * gy, (0, 0), window, borderType=border)
    c = cv2.GaussianBlur(gy * gy, (0, 0), window, borderType=border)
    lam = 0.5 * (a + c - np.sqrt((a - c) ** 2 + 4 * b * b))
    return np.sqrt(np.maximum(lam, 0))


# Variance floor of the local normalisation: (2 gray levels of 255)^2, so that 8-bit
# quantisation and JPEG noise in flat regions are not stretched to full range.
_LCN_VAR_FLOOR = (2.0 / 255.0) ** 2


def _local_moments(gray: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-windowed local mean and standard deviation of an (H, W) float32 image."""
    mu = cv2.GaussianBlur(gray, (0, 0), sigma)
    var = cv2.GaussianBlur((gray - mu) ** 2, (0, 0), sigma)
    return mu, np.sqrt(np.maximum(var, 0.0))


def local_contrast(gray: np.ndarray, sigma: float) -> np.ndarray:
    """Local contrast normalisation of an (H, W) float32 image: ``(g - mean) / std`` over a
    Gaussian window of ``sigma`` px (std floored at 2 gray levels), mapped so that +-3 std
    spans 0..1 and clipped. Flat regions stay mid-gray; the haze's gradient is removed."""
    mu, sd = _local_moments(gray, sigma)
    z = (gray - mu) / np.sqrt(sd * sd + _LCN_VAR_FLOOR)
    return np.clip(z / 6.0 + 0.5, 0.0, 1.0)


def haze_weight(gray: np.ndarray, sigma: float, texture: tuple[float, float]) -> float:
    """How much local normalisation an (H, W) gray image in 0..1 gets (0..1): 1 when the
    median local deviation (window ``sigma`` px) is at most ``texture[0]``, 0 from
    ``texture[1]`` on, linear between. A per-image scalar, so consecutive frames, whose
    haze differs little, are normalised alike."""
    lo, hi = texture
    m = float(np.median(_local_moments(gray, sigma)[1]))
    return float(np.clip((hi - m) / (hi - lo), 0.0, 1.0))


def texture_weight(gray: np.ndarray, cfg: StereoConfig, scale: float = 1.0) -> np.ndarray:
    """Texture weight in [0, 1): ``t^2 / (t^2 + texture_ref^2)``, (H, W) -> (H, W).

    ``t`` = :func:`texture_strength` of an image resized by ``scale`` (window and gradients
    converted back to full-resolution pixels). The reference is absolute (gray levels per
    pixel), not relative to the image's contrast: a washed-out image has weak gradients and
    must not be stretched into confident texture. Sensor noise alone gives ``t`` well below
    the default reference (see docs/stereo.md).
    """
    window = max(0.5, cfg.texture_window * scale)
    t = texture_strength(gray, window) * scale
    t2 = t * t
    return t2 / (t2 + cfg.texture_ref**2)


Planes = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""A 3-vector field as three (B, H, W) planes (x, y, z): cheaper than (B, H, W, 3) on CPU."""


def _bview(x: torch.Tensor) -> torch.Tensor:
    return x.view(-1, 1, 1)


def _ray_planes(K: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> Planes:
    """Unit rays through pixels ``(u, v)`` (broadcastable to (B, H, W)) of pinhole ``K``."""
    x = (u - _bview(K[:, 0, 2])).div_(_bview(K[:, 0, 0]))
    y = (v - _bview(K[:, 1, 2])).div_(_bview(K[:, 1, 1]))
    inv = torch.add(x * x, y * y).add_(1.0).rsqrt_()  # (B, H, W): u, v broadcast
    # In place where x (y) already has the full shape (u, v per pixel, e.g. matched pixels).
    x = x.mul_(inv) if x.shape == inv.shape else x * inv
    y = y.mul_(inv) if y.shape == inv.shape else y * inv
    return x, y, inv


def _rotate(R: torch.Tensor, p: Planes) -> Planes:
    """(B, 3, 3) rotation applied to planes."""
    tmp = torch.empty_like(p[0])
    out = []
    for i in range(3):
        o = p[0] * _bview(R[:, i, 0])
        o += torch.mul(p[1], _bview(R[:, i, 1]), out=tmp)
        o += torch.mul(p[2], _bview(R[:, i, 2]), out=tmp)
        out.append(o)
    return tuple(out)  # type: ignore[return-value]


def _grid(B: int, H: int, W: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates u (1, 1, W) and v (1, H, 1), broadcastable to (B, H, W)."""
    u = torch.arange(W, device=like.device, dtype=like.dtype).view(1, 1, W)
    v = torch.arange(H, device=like.device, dtype=like.dtype).view(1, H, 1)
    return u, v


def pixel_rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Unit rays through the pixel centres, (B, 3, 3) intrinsics -> (B, H, W, 3), camera frame."""
    u, v = _grid(K.shape[0], height, width, K)
    x, y, z = _ray_planes(K, u, v)
    return torch.stack(torch.broadcast_tensors(x, y, z), -1)


def sample_flow(flow: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample (B, H, W, 2) flow at pixels (u, v), each (B, H, W) -> (B, H, W, 2).

    Outside the image the border value is returned; callers mask those pixels.
    """
    _, H, W, _ = flow.shape
    # Normalized coordinates written into one (B, H, W, 2) grid (no interleaving stack).
    # (np.broadcast_shapes: torch.broadcast_shapes imports sympy on its first call, ~1 s.)
    shape = np.broadcast_shapes(tuple(u.shape), tuple(v.shape))
    grid = torch.empty((*shape, 2), dtype=u.dtype, device=u.device)
    torch.add(u, 0.5, out=grid[..., 0])
    torch.add(v, 0.5, out=grid[..., 1])
    grid.mul_(grid.new_tensor((2.0 / W, 2.0 / H))).sub_(1.0)
    out = F.grid_sample(  # align_corners=False <=> integer coordinates are pixel centres
        flow.permute(0, 3, 1, 2),
        grid,
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return out.permute(0, 2, 3, 1)


def _dot(a: Planes, b: Planes, tmp: torch.Tensor | None = None) -> torch.Tensor:
    """``a . b`` summed in x, y, z order (broadcast planes)."""
    o = a[0] * b[0]
    if tmp is None or tmp.shape != o.shape:
        tmp = torch.empty_like(o)
    o += torch.mul(a[1], b[1], out=tmp)
    o += torch.mul(a[2], b[2], out=tmp)
    return o


def _midpoint(d_a: Planes, d_b: Planes, t: Planes) -> tuple[torch.Tensor, ...]:
    b = _dot(d_a, d_b)
    tmp = torch.empty_like(b)
    d = _dot(d_a, t, tmp)
    e = _dot(d_b, t, tmp)
    # |d_a x d_b|^2 = 1 - b^2 without the cancellation of 1 - b^2 at small angles.
    den = None
    for i, j in ((1, 2), (2, 0), (0, 1)):
        c = d_a[i] * d_b[j]
        c -= torch.mul(d_a[j], d_b[i], out=tmp)
        c.mul_(c)
        den = c if den is None else den.add_(c)
    s_a = d.sub_(torch.mul(b, e, out=tmp)).div_(den)
    s_b = (b * s_a).sub_(e)
    return s_a, s_b, b, den


def triangulate_midpoint(
    d_a: torch.Tensor, d_b: torch.Tensor, t_ab: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closest points of two ray bundles: camera a at the origin, camera b at ``t_ab``.

    Args:
        d_a: (B, H, W, 3) unit rays of camera a (frame a).
        d_b: (B, H, W, 3) unit rays of the matched pixels of camera b, rotated into frame a.
        t_ab: (B, 3) centre of camera b in frame a.

    Returns:
        ``s_a``, ``s_b`` (B, H, W): distances along each ray minimising
        ``|s_a d_a - (t_ab + s_b d_b)|``; ``cos_par`` (B, H, W): cosine of the ray angle.
        Parallel rays give non-finite distances (callers mask them by the angle).
    """
    t = tuple(_bview(t_ab[:, k]) for k in range(3))
    s_a, s_b, b, _ = _midpoint(d_a.unbind(-1), d_b.unbind(-1), t)  # type: ignore[arg-type]
    return s_a, s_b, b


@dataclass
class PairGeometry:
    """Per-pixel result of :func:`flow_pointmap` for the pixels of image a (frame a)."""

    depth: torch.Tensor
    """(B, H, W) distance along each pixel's ray [m] (``fallback_depth`` where invalid)."""
    w: torch.Tensor
    """(B, H, W) geometric weight in [0, 1] (precision x consistency gates x validity)."""
    fb_error: torch.Tensor
    """(B, H, W) forward-backward flow error [full-resolution px]."""
    reproj_error: torch.Tensor
    """(B, H, W) reprojection error of the triangulated point in image b [full-res px]."""
    parallax: torch.Tensor
    """(B, H, W) triangulation angle [rad]."""
    valid: torch.Tensor
    """(B, H, W) bool: triangulated in front of both cameras within the depth range."""


def flow_pointmap(
    flow_ab: torch.Tensor,
    flow_ba: torch.Tensor,
    K: torch.Tensor,
    T_ab: torch.Tensor,
    cfg: StereoConfig,
    pixel_scale: float = 1.0,
    rays_a: Planes | None = None,
) -> PairGeometry:
    """Triangulate image a's pixels from dense flow and the known relative pose.

    Each pixel p of a is matched to ``q = p + flow_ab(p)`` in b; the two rays are intersected
    by the midpoint method (:func:`triangulate_midpoint`) and the point is kept on p's ray.
    The weight ``w`` is a depth-precision term times two outlier gates:

    * ``1 / (1 + (r / rel_depth_ref)^2)`` with the predicted relative depth error
      ``r = e / (f * angle)``: ``e = sqrt(flow_sigma^2 + e_fb^2 / 4 + e_rep^2)`` [px] is the
      flow error, ``f * angle`` the parallax in pixels (depth error grows as the ray angle
      shrinks: small baselines, pixels near the epipole);
    * ``exp(-(e_fb / sigma_fb)^2)``, the forward-backward error ``|flow_ab(p) + flow_ba(q)|``
      (occlusions, mismatches);
    * ``exp(-(e_rep / sigma_reproj)^2)``, the distance between q and the reprojection of the
      point into b (flow off the epipolar line of the known pose: a wrong match or pose).

    Args:
        flow_ab: (B, H, W, 2) flow a -> b in pixels.
        flow_ba: (B, H, W, 2) flow b -> a, for the forward-backward check.
        K: (B, 3, 3) pinhole intrinsics of these (flow-resolution) images, shared by a and b.
        T_ab: (B, 4, 4) pose of camera b in camera a's frame (``p_a = T_ab p_b``).
        cfg: thresholds (pixel errors in full-resolution pixels).
        pixel_scale: size of the flow image relative to the full-resolution image; pixel
            errors are divided by it so the thresholds keep their full-resolution meaning.
        rays_a: the unit pixel rays of image a as (x, y, z) planes (``_ray_planes`` of the
            pixel grid), when the caller has them; computed otherwise.
    """
    B, H, W, _ = flow_ab.shape
    dt = flow_ab.dtype
    K = K.to(dt)
    R = T_ab[:, :3, :3].to(dt)
    t = tuple(_bview(T_ab[:, k, 3].to(dt)) for k in range(3))
    u, v = _grid(B, H, W, flow_ab)
    # Channel planes (contiguous when the flow is stored planar, see StereoModel._flows).
    fu, fv = flow_ab[..., 0], flow_ab[..., 1]
    qu = u + fu
    qv = v + fv
    back = sample_flow(flow_ba, qu, qv)
    fb = (fu + back[..., 0]).pow_(2).add_((fv + back[..., 1]).pow_(2)).sqrt_()
    inside = qu >= 0
    inside &= qu <= W - 1
    inside &= qv >= 0
    inside &= qv <= H - 1

    d_a = _ray_planes(K, u, v) if rays_a is None else rays_a
    d_b = _rotate(R, _ray_planes(K, qu, qv))
    s_a, s_b, cos_par, sin2 = _midpoint(d_a, d_b, t)
    par = torch.atan2(sin2.sqrt_(), cos_par)
    # The depth-range tests also reject non-finite s_a (NaN and +-inf fail them).
    valid = inside
    valid &= par > 1e-4
    valid &= s_a > cfg.min_depth
    valid &= s_a < cfg.max_depth
    valid &= s_b > cfg.min_depth
    valid &= s_b < cfg.max_depth
    depth = torch.where(valid, s_a, cfg.fallback_depth)

    # Reprojection of the on-ray point into image b: a flow vector off the epipolar line
    # cannot be triangulated exactly and betrays a wrong match. X_b = R^T (X_a - t).
    X = tuple((d_a[k] * depth).sub_(t[k]) for k in range(3))
    Xb = _rotate(R.transpose(1, 2), X)  # type: ignore[arg-type]
    zb = Xb[2].clamp_min_(1e-6)
    du = Xb[0].mul_(_bview(K[:, 0, 0])).div_(zb).add_(_bview(K[:, 0, 2])).sub_(qu)
    dv = Xb[1].mul_(_bview(K[:, 1, 1])).div_(zb).add_(_bview(K[:, 1, 2])).sub_(qv)
    rep = torch.where(valid, du.mul_(du).add_(dv.mul_(dv)).sqrt_(), float("inf"))
    fb = fb.div_(pixel_scale)
    rep = rep.div_(pixel_scale)
    # Expected relative depth error: flow error over the parallax in full-resolution pixels.
    f_full = _bview(K[:, 0, 0]) / pixel_scale
    e_flow = (fb * 0.25).mul_(fb).add_(cfg.flow_sigma**2).add_(rep * rep).sqrt_()
    rel_err = e_flow.div_((par * f_full).clamp_min_(1e-9))
    w = (
        (fb / cfg.sigma_fb)
        .pow_(2)
        .neg_()
        .exp_()
        .mul_((rep / cfg.sigma_reproj).pow_(2).neg_().exp_())
        .div_(rel_err.div_(cfg.rel_depth_ref).pow_(2).add_(1.0))
    )
    # w lies in [0, 1] or is NaN, so ``w >= 0`` is its finiteness test.
    w = torch.where(valid & (w >= 0), w, 0.0)
    return PairGeometry(depth=depth, w=w, fb_error=fb, reproj_error=rep, parallax=par, valid=valid)


def plane_homography(K: np.ndarray, T_ab: np.ndarray, depth: float | None) -> np.ndarray:
    """3x3 map from pixels of a to pixels of b for the plane ``z = depth`` in frame a.

    ``x_b ~ K (R_ba + t_ba n^T / depth) K^-1 x_a`` with ``n = (0, 0, 1)`` and
    ``T_ba = T_ab^-1``; ``depth=None`` gives the infinite homography (rotation only).
    """
    T_ba = np.linalg.inv(T_ab)
    M = T_ba[:3, :3].copy()
    if depth is not None:
        M[:, 2] += T_ba[:3, 3] / depth
    return K @ M @ np.linalg.inv(K)


def compose_homography_flow(
    flow: np.ndarray, Hm: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """Flow (h, w, 2) from a to ``b(Hm x)`` -> flow from a to b: ``q = Hm (p + flow(p))``.

    Computed in float64; written into ``out`` ((h, w, 2), any strides, e.g. a view of planar
    storage) when given, else into a new array of ``flow``'s dtype.
    """
    h, w = flow.shape[:2]
    cu = np.arange(w, dtype=np.float64)[None, :]
    cv = np.arange(h, dtype=np.float64)[:, None]
    u = cu + flow[..., 0]
    v = cv + flow[..., 1]
    tmp = np.empty_like(u)

    def affine(r: int) -> np.ndarray:  # Hm[r, 0] u + Hm[r, 1] v + Hm[r, 2]
        x = np.multiply(Hm[r, 0], u)
        x += np.multiply(Hm[r, 1], v, out=tmp)
        x += Hm[r, 2]
        return x

    den = affine(2)
    np.copyto(den, 1e-9, where=np.abs(den, out=tmp) < 1e-9)
    if out is None:
        out = np.empty_like(flow)
    qu = affine(0)
    qu /= den
    qv = affine(1)
    qv /= den
    np.subtract(qu, cu, out=out[..., 0])
    np.subtract(qv, cv, out=out[..., 1])
    return out


@dataclass
class StereoFeatures:
    """Per-image cache of :class:`StereoModel` (opaque to callers)."""

    flow_images: list[np.ndarray]
    """B uint8 (h, w) grayscale images at the flow resolution."""
    D: torch.Tensor
    """(B, H, W, d) unit descriptors."""
    w_tex: torch.Tensor
    """(B, H, W) texture SNR weight in [0, 1)."""
    Q: torch.Tensor
    """(B, H, W) descriptor confidence ``q_max * w_tex`` (per image, so computed once)."""


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """(B, 3, 3) intrinsics for images resized by (sx, sy), pixel-centre aware."""
    K = K.clone()
    K[:, 0, 0] *= sx
    K[:, 1, 1] *= sy
    K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return K


def _resize(x: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(B, C, h, w) -> (B, C, H, W) bilinear, pixel-centre aligned (from a 2x flow image: the
    mean of each 2x2 block)."""
    if x.shape[-2:] == (H, W):
        return x
    return F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)


def _lower_median(x: torch.Tensor) -> torch.Tensor:
    """``torch.median`` of a non-empty 1-D tensor (the lower middle value for even sizes)."""
    if x.device.type != "cpu":
        return x.median()
    # A selection (np.partition) instead of torch's CPU median: same value, ~3x cheaper.
    xn = x.numpy()
    k = (xn.size - 1) // 2
    return torch.from_numpy(np.partition(xn, k)[k : k + 1]).reshape(())


def _filled_depth(
    geo: PairGeometry, fallback: float, out: torch.Tensor | None = None
) -> torch.Tensor:
    """Ray depth (B, h, w) with invalid pixels set to the image's median valid depth, so that
    upsampling does not blend valid depths with the arbitrary fallback (into ``out`` if
    given)."""
    if out is None:
        out = torch.empty_like(geo.depth)
    for d, v, o in zip(geo.depth, geo.valid, out, strict=True):
        fill = _lower_median(d[v]) if bool(v.any()) else d.new_tensor(fallback)
        torch.where(v, d, fill, out=o)
    return out


class StereoModel(PointmapModel):
    """Dense optical flow + known pose -> metric pointmaps (issue 5). See the module docstring.

    ``K`` (B, 3, 3) are the pinhole intrinsics of the preprocessed images (both images of a pair
    share them); ``T_ij`` (B, 4, 4) is required. Image filtering and flow run on the CPU with
    OpenCV (in :meth:`encode`, cached per image); triangulation and confidences run in torch on
    ``device``; outputs are on ``device``.

    Geometry is computed at the flow resolution (``flow_scale``, ``flow_min_width``) and
    resized bilinearly to the image's; the points stay exactly on the full-resolution pixel
    rays.
    """

    name = "stereo"
    needs_pose = True
    metric = True

    def __init__(
        self, config: StereoConfig | None = None, device: torch.device | str | None = "cpu"
    ) -> None:
        super().__init__(resolve_device(device))
        self.config = config or StereoConfig()
        self.desc_dim = self.config.desc_dim
        self._dis = None
        self._ray_cache: tuple[tuple, torch.Tensor] | None = None

    def _rays(self, K: torch.Tensor, H: int, W: int) -> torch.Tensor:
        """Full-resolution unit pixel rays (B, H, W, 3), cached for the last (K, H, W)."""
        key = (H, W, tuple(K.flatten().tolist()))
        if self._ray_cache is None or self._ray_cache[0] != key:
            self._ray_cache = (key, pixel_rays(K.to(torch.float32), H, W).contiguous())
        return self._ray_cache[1]

    def _flow_engine(self):
        # One DIS instance per model: reusing it avoids rebuilding its buffers for every pair.
        if self._dis is None:
            self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[self.config.flow_preset])
            if self.config.flow_finest_scale is not None:
                self._dis.setFinestScale(self.config.flow_finest_scale)
            if self.config.flow_smoothness is not None:
                self._dis.setVariationalRefinementAlpha(self.config.flow_smoothness)
        return self._dis

    def _flow_size(self, H: int, W: int) -> tuple[int, int]:
        cfg = self.config
        up = cfg.flow_upsample_width
        if up is not None and up > W:
            s = min(cfg.flow_max_upscale, up / W)
        else:
            s = max(cfg.flow_scale, min(1.0, cfg.flow_min_width / W))
        return max(8, round(H * s)), max(8, round(W * s))

    def encode(self, img: torch.Tensor) -> EncodedImage:
        """Flow images, descriptors ``D`` and texture weights of (B, 3, H, W) images in [-1, 1]."""
        if img.dim() != 4 or img.shape[1] != 3:
            raise ValueError(f"expected images (B, 3, H, W), got {tuple(img.shape)}")
        if not img.is_floating_point():
            raise ValueError(
                f"expected float images in [-1, 1], got {img.dtype} (bytes 0..255? use "
                "(x / 255 - 0.5) / 0.5)"
            )
        cfg = self.config
        gray = to_gray(img)
        _, H, W = gray.shape
        h, w = self._flow_size(H, W)
        B = gray.shape[0]
        flow_images = []
        D = np.empty((B, H, W, cfg.desc_dim), np.float32)
        w_tex = np.empty((B, H, W), np.float32)
        for k, g in enumerate(gray):
            interp = cv2.INTER_AREA if w < W else cv2.INTER_CUBIC
            small = g if (h, w) == (H, W) else cv2.resize(g, (w, h), interpolation=interp)
            f = small
            if cfg.flow_normalize:
                lo, hi = np.percentile(small, (1, 99))
                f = (small - lo) / max(hi - lo, 1e-3)
            if cfg.haze_sigma is not None:
                a = haze_weight(g, cfg.haze_sigma, cfg.haze_texture)
                if a > 0:
                    lcn = local_contrast(small, cfg.haze_sigma * w / W)
                    f = a * lcn + (1 - a) * np.clip(f, 0.0, 1.0)
            flow_images.append(np.clip(f * 255.0 + 0.5, 0, 255).astype(np.uint8))
            dense_descriptors(g, cfg.desc_scales, out=D[k])
            wt = texture_weight(small, cfg, w / W)
            if wt.shape != g.shape:
                cv2.resize(wt, (W, H), w_tex[k], interpolation=cv2.INTER_LINEAR)
            else:
                w_tex[k] = wt
        feats = StereoFeatures(
            flow_images=flow_images,
            D=torch.from_numpy(D).to(self.device),
            w_tex=torch.from_numpy(w_tex).to(self.device),
            Q=torch.from_numpy(cfg.q_max * w_tex).to(self.device),
        )
        return EncodedImage(image=img, features=feats)

    def _flows(
        self, a: list[np.ndarray], b: list[np.ndarray], T_ab: np.ndarray, K: np.ndarray
    ) -> torch.Tensor:
        """DIS flow a -> b at the flow resolution, (B, h, w, 2), guided by the known pose.

        Image b is first warped by the homography of the plane ``z = flow_prior_depth`` in
        frame a (:func:`plane_homography`), which removes the rotation and most of the
        translation flow; DIS finds the residual and the flow is composed back through the
        homography. ``T_ab`` (B, 4, 4) and ``K`` (B, 3, 3) are float64 numpy arrays.
        """
        dis = self._flow_engine()
        h, w = a[0].shape
        # Planar storage (B, 2, h, w), returned as a (B, h, w, 2) view: flow_pointmap and
        # grid_sample then read contiguous u and v planes.
        out = np.empty((len(a), 2, h, w), np.float32)
        for k, (ia, ib) in enumerate(zip(a, b, strict=True)):
            Hm = plane_homography(K[k], T_ab[k], self.config.flow_prior_depth)
            warped = cv2.warpPerspective(
                ib,
                Hm,
                (w, h),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            compose_homography_flow(dis.calc(ia, warped, None), Hm, out[k].transpose(1, 2, 0))
        return torch.from_numpy(out).to(self.device).permute(0, 2, 3, 1)

    def predict_encoded(
        self,
        enc_i: EncodedImage,
        enc_j: EncodedImage,
        T_ij: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
    ) -> PairPrediction:
        """Pointmaps of the pair in frame i; ``T_ij`` and ``K`` are required."""
        fi: StereoFeatures = enc_i.features
        fj: StereoFeatures = enc_j.features
        if not isinstance(fi, StereoFeatures) or not isinstance(fj, StereoFeatures):
            raise TypeError("StereoModel.predict_encoded needs encodings from StereoModel.encode")
        B, H, W, _ = fi.D.shape
        if fj.D.shape[:3] != (B, H, W):
            raise ValueError(
                f"image sizes differ: {tuple(fi.D.shape[:3])} vs {tuple(fj.D.shape[:3])}"
            )
        T_ij, K = self._check_pose(T_ij, K, B)
        cfg = self.config
        dev = self.device
        moving = (T_ij[:, :3, 3].norm(dim=-1) >= cfg.min_baseline).tolist()
        idx = [b for b in range(B) if moving[b]]
        if len(idx) == B:
            maps = self._pair_maps(fi.flow_images, fj.flow_images, T_ij, K, H, W)
        else:
            # Zero baseline (e.g. a frame paired with itself): fallback depth, weight 0.
            maps = torch.zeros(B, 4, H, W, device=dev)
            maps[:, :2] = cfg.fallback_depth
            if idx:
                sel = torch.tensor(idx, device=dev)
                a = [fi.flow_images[b] for b in idx]
                b = [fj.flow_images[b] for b in idx]
                maps[sel] = self._pair_maps(a, b, T_ij[sel], K[sel], H, W)
        depth_i, depth_j, w_i, w_j = maps.unbind(1)
        rays = self._rays(K, H, W)  # (B, H, W, 3)
        X_ii = rays * depth_i.unsqueeze(-1)
        # Points of image j, triangulated in frame j, expressed in frame i: R X_jj + t.
        R = T_ij[:, :3, :3].to(torch.float32)
        t = T_ij[:, :3, 3].to(torch.float32)
        X_jj = (rays * depth_j.unsqueeze(-1)).view(B, H * W, 3)
        # bmm then add: the same values as baddbmm(t, X_jj, R^T), cheaper for k = 3.
        X_ji = torch.bmm(X_jj, R.transpose(1, 2)).add_(t.unsqueeze(1)).view(B, H, W, 3)
        return PairPrediction(
            X_ii=X_ii,
            X_ji=X_ji,
            C_i=(w_i * cfg.c_gain).mul_(fi.w_tex).add_(1.0),
            C_j=(w_j * cfg.c_gain).mul_(fj.w_tex).add_(1.0),
            D_i=fi.D,
            D_j=fj.D,
            Q_i=fi.Q,
            Q_j=fj.Q,
        )

    def _pair_maps(
        self,
        a: list[np.ndarray],
        b: list[np.ndarray],
        T_ij: torch.Tensor,
        K: torch.Tensor,
        H: int,
        W: int,
    ) -> torch.Tensor:
        """Depths and weights of moving pairs from their flow images ``a``, ``b`` (B lists),
        resized to (H, W): (B, 4, H, W) as ``depth_i, depth_j, w_i, w_j``."""
        cfg = self.config
        h, w = a[0].shape
        T_inv = torch.linalg.inv(T_ij)
        K_small = scale_intrinsics(K, w / W, h / H)
        K_np, T_np, Ti_np = (x.cpu().numpy() for x in (K_small, T_ij, T_inv))
        fwd = self._flows(a, b, T_np, K_np)
        bwd = self._flows(b, a, Ti_np, K_np)
        K_f = K_small.to(fwd.dtype)
        rays = _ray_planes(K_f, *_grid(len(a), h, w, K_f))  # shared by both directions
        gi = flow_pointmap(fwd, bwd, K_small, T_ij, cfg, w / W, rays)
        gj = flow_pointmap(bwd, fwd, K_small, T_inv, cfg, w / W, rays)
        small = torch.empty(len(a), 4, h, w, dtype=gi.depth.dtype, device=self.device)
        _filled_depth(gi, cfg.fallback_depth, out=small[:, 0])
        _filled_depth(gj, cfg.fallback_depth, out=small[:, 1])
        small[:, 2] = gi.w
        small[:, 3] = gj.w
        return _resize(small, H, W)

    def _check_pose(
        self, T_ij: torch.Tensor | None, K: torch.Tensor | None, B: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if T_ij is None or K is None:
            raise ValueError("the stereo backend needs the relative pose T_ij and intrinsics K")
        T_ij = torch.as_tensor(T_ij).to(self.device, torch.float64)
        K = torch.as_tensor(K).to(self.device, torch.float64)
        if T_ij.dim() == 2:
            T_ij = T_ij.expand(B, 4, 4)
        if K.dim() == 2:
            K = K.expand(B, 3, 3)
        if T_ij.shape != (B, 4, 4) or K.shape != (B, 3, 3):
            raise ValueError(
                f"expected T_ij (B, 4, 4) and K (B, 3, 3) with B={B}, got "
                f"{tuple(T_ij.shape)} and {tuple(K.shape)}"
            )
        if not (torch.isfinite(T_ij).all() and torch.isfinite(K).all()):
            raise ValueError("T_ij and K must be finite")
        return T_ij, K
