"""Imaging-sonar image geometry: beam/range tables and polar <-> cartesian remaps.

Conventions (see :mod:`sonar_mast3r.io.sonar`):

* Polar image (n_ranges, n_beams): row ``p`` is the range bin centred at
  ``(p + 0.5) * range_resolution``; column ``b`` is the beam at azimuth
  ``(b + 0.5) * fov / n_beams - fov / 2`` (increasing azimuth = +y_S).
* Cartesian (Oculus fan) image (n_ranges, W): pixel ``(i, j)`` lies at lateral
  ``x = j - (W - 1) / 2`` and forward ``y = n_ranges - i`` pixels (one pixel = one range bin),
  i.e. range ``hypot(x, y) * range_resolution`` and azimuth ``atan2(x, y)``; row 0 is the far
  edge and the sonar head sits just below the last row.
* Mirroring: with ``geometry.cartesian_mirrored`` the stored columns run the other way
  (``x = (W - 1) / 2 - j``). The OASIS tank recording is not mirrored in this sense (the
  reference implementation's two flips cancel), see :func:`cartesian_column_sign`.

Two families of remaps live here:

* Our own, self-consistent bilinear remaps (:func:`cartesian_to_polar`,
  :func:`polar_to_cartesian`), batched torch, used by the ``exact`` carving mode.
* The published OASIS maps (:func:`oasis_cart2pol_index`, :func:`oasis_pol2cart_maps`), which
  are *not* self-consistent (centre column 361 vs 360.5, polar row ``p`` = range ``p + 1`` vs
  ``p``); they are reproduced bit for bit for the ``reference`` mode
  (``shared/data/oasis_tank/README.md``, "The OASIS acoustic carving algorithm").
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (torch convention)

from sonar_mast3r.io.sonar import SonarGeometry


def beam_table(geometry: SonarGeometry) -> np.ndarray:
    """Azimuth of every beam centre, float64 (n_beams,) radians, increasing."""
    return geometry.beam_angles()


def range_table(geometry: SonarGeometry) -> np.ndarray:
    """Range of every bin centre, float64 (n_ranges,) metres, increasing."""
    return geometry.ranges()


def cartesian_column_sign(geometry: SonarGeometry) -> float:
    """+1 when stored cartesian columns grow with +y_S (azimuth), -1 when they shrink.

    The OASIS reference mirrors tank images on load and mirrors them back before projecting
    voxels, so its *net* reading of a stored image is "+y_S is on the right" (``README``,
    "Mirroring / which side is which"), and the OASIS reader sets ``cartesian_mirrored=False``.
    Carving the tank recording both ways confirms it: this reading gives a sharp floor and
    tank wall, the flipped one smears them (see ``docs/acoustic.md``).
    """
    return -1.0 if geometry.cartesian_mirrored else 1.0


def cartesian_center_column(geometry: SonarGeometry) -> float:
    """Column of the sonar head in the cartesian image: ``(W - 1) / 2``."""
    return (geometry.cartesian_shape()[1] - 1) / 2.0


def polar_to_cartesian_coords(
    geometry: SonarGeometry, ranges_px: torch.Tensor, azimuths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cartesian pixel coordinates (column, row) of points at ``ranges_px`` (pixels) and
    ``azimuths`` (radians); both (...,), result float tensors of the same shape."""
    col = cartesian_center_column(geometry) + cartesian_column_sign(geometry) * ranges_px * (
        torch.sin(azimuths)
    )
    row = geometry.n_ranges - ranges_px * torch.cos(azimuths)
    return col, row


def cartesian_to_polar_maps(
    geometry: SonarGeometry, device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Source (column, row) in the cartesian image of every polar pixel, float32
    (n_ranges, n_beams) each, at bin centres (range ``p + 0.5`` px, beam-centre azimuths)."""
    r = torch.as_tensor(range_table(geometry) / geometry.range_resolution, device=device)
    a = torch.as_tensor(beam_table(geometry), device=device)
    col, row = polar_to_cartesian_coords(geometry, r[:, None], a[None, :])
    return col.float(), row.float()


def polar_to_cartesian_maps(
    geometry: SonarGeometry, device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Source (beam, range-bin) fractional indices in the polar image of every cartesian
    pixel, float32 (n_ranges, W) each; pixels outside the fan map outside the polar image."""
    h, w = geometry.cartesian_shape()
    i = torch.arange(h, device=device, dtype=torch.float64)[:, None]
    j = torch.arange(w, device=device, dtype=torch.float64)[None, :]
    x = (j - cartesian_center_column(geometry)) * cartesian_column_sign(geometry)
    y = geometry.n_ranges - i
    r_px = torch.sqrt(x * x + y * y)
    az = torch.atan2(x, y)
    beams = torch.as_tensor(beam_table(geometry), device=device)
    b = _fractional_index(beams, az)
    p = r_px * geometry.range_resolution
    rng = torch.as_tensor(range_table(geometry), device=device)
    q = _fractional_index(rng, p)
    return b.float(), q.float()


def _fractional_index(table: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Fractional index of ``values`` in an increasing ``table`` (linear between entries,
    linear extrapolation outside)."""
    n = table.numel()
    k = torch.searchsorted(table.contiguous(), values.contiguous().reshape(-1)).clamp(1, n - 1)
    t0, t1 = table[k - 1], table[k]
    frac = (values.reshape(-1) - t0) / (t1 - t0)
    return (k - 1 + frac).reshape(values.shape)


def remap_bilinear(images: torch.Tensor, map_x: torch.Tensor, map_y: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup ``out[..., i, j] = images[..., map_y[i, j], map_x[i, j]]``, zero outside.

    Args:
        images: (B, H, W) any real dtype.
        map_x, map_y: (H', W') source column / row in pixels (pixel centres are integers).

    Returns:
        (B, H', W') float32.
    """
    b, h, w = images.shape
    gx = 2.0 * (map_x + 0.5) / w - 1.0
    gy = 2.0 * (map_y + 0.5) / h - 1.0
    grid = torch.stack((gx, gy), -1)[None].expand(b, -1, -1, -1).to(images.device, torch.float32)
    out = F.grid_sample(
        images[:, None].float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return out[:, 0]


def cartesian_to_polar(images: torch.Tensor, geometry: SonarGeometry) -> torch.Tensor:
    """Resample cartesian fan images (B, H, W) to polar (B, n_ranges, n_beams), bilinear."""
    mx, my = cartesian_to_polar_maps(geometry, images.device)
    return remap_bilinear(images, mx, my)


def polar_to_cartesian(images: torch.Tensor, geometry: SonarGeometry) -> torch.Tensor:
    """Resample polar images (B, n_ranges, n_beams) to cartesian fan images (B, H, W)."""
    mx, my = polar_to_cartesian_maps(geometry, images.device)
    return remap_bilinear(images, mx, my)


def to_polar(images: torch.Tensor, geometry: SonarGeometry) -> torch.Tensor:
    """Frames in ``geometry.layout`` -> polar float32 (B, n_ranges, n_beams)."""
    if geometry.layout == "polar":
        return images.float()
    return cartesian_to_polar(images, geometry)


# --- the published OASIS maps (reference mode) ------------------------------------------------


def oasis_cart2pol_index(geometry: SonarGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Integer source (row, column) in the *left-right flipped* cartesian image of each polar
    pixel, as the published ``cart2pol`` computes it (nearest neighbour, numpy round half to
    even): polar row ``p`` means range ``p + 1`` px, centre column ``W / 2``.

    Returns int64 (n_ranges, n_beams) arrays; entries outside the image must read 0.
    """
    h, w = geometry.cartesian_shape()
    fov, nb = geometry.azimuth_fov, geometry.n_beams
    r = np.arange(1, h + 1, dtype=np.float64)[:, None]
    theta = (np.arange(nb, dtype=np.float64)[None, :] + 0.5) * (fov / nb) - fov / 2
    col = np.round(r * np.sin(theta) + w / 2)
    row = (h - 1) - np.round(r * np.cos(theta))
    return row.astype(np.int64), col.astype(np.int64)


def oasis_pol2cart_maps(geometry: SonarGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The published ``pol2cart`` float32 maps (map_x = polar column, map_y = polar row) for
    every cartesian pixel: ``x = j - (W-1)/2``, ``y = H - i``,
    ``map_x = (nb - 1)/2 + atan(x / y) * nb / fov``, ``map_y = hypot(x, y)``."""
    h, w = geometry.cartesian_shape()
    x = np.arange(w, dtype=np.float64)[None, :] - (w - 1) / 2
    y = h - np.arange(h, dtype=np.float64)[:, None]
    nb = geometry.n_beams
    map_x = (nb - 1) / 2 + np.arctan(x / y) * nb / geometry.azimuth_fov
    map_y = np.sqrt(x**2 + y**2)
    return map_x.astype(np.float32), map_y.astype(np.float32)


def oasis_pol2cart(polar: np.ndarray, geometry: SonarGeometry) -> np.ndarray:
    """Published ``pol2cart``: ``cv2.remap`` of uint8 polar images (B, n_ranges, n_beams) with
    the float32 maps of :func:`oasis_pol2cart_maps`, ``INTER_LINEAR``, constant 0 border.

    OpenCV itself is called (not re-implemented): which edge pixels come out exactly 255
    depends on its interpolation arithmetic (fixed point in OpenCV 4, float in OpenCV 5), and
    the reference mode must agree with the published code run on the same OpenCV build.

    Returns uint8 (B, H, W).
    """
    import cv2

    map_x, map_y = oasis_pol2cart_maps(geometry)
    h, w = geometry.cartesian_shape()
    out = np.empty((polar.shape[0], h, w), dtype=np.uint8)
    for k in range(polar.shape[0]):  # one OpenCV call per frame (a C loop inside)
        cv2.remap(np.ascontiguousarray(polar[k]), map_x, map_y, cv2.INTER_LINEAR, dst=out[k])
    return out


def oasis_cart2pol(images: torch.Tensor, geometry: SonarGeometry) -> torch.Tensor:
    """Published ``cart2pol`` on already left-right flipped cartesian images: uint8
    (B, H, W) -> uint8 (B, n_ranges, n_beams), nearest neighbour, 0 outside the image."""
    b, h, w = images.shape
    row, col = (torch.as_tensor(a, device=images.device) for a in oasis_cart2pol_index(geometry))
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    idx = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).reshape(1, -1).expand(b, -1)
    out = torch.gather(images.reshape(b, h * w), 1, idx).reshape(b, *row.shape)
    return out * inside.to(out.dtype)


def fan_mask(geometry: SonarGeometry) -> np.ndarray:
    """bool (H, W): cartesian pixels inside the fan (azimuth and max range)."""
    h, w = geometry.cartesian_shape()
    x = np.arange(w)[None, :] - (w - 1) / 2
    y = h - np.arange(h)[:, None]
    r = np.hypot(x, y)
    return (np.abs(np.arctan2(x, y)) <= geometry.azimuth_fov / 2) & (r <= geometry.n_ranges)


def angular_pixels(geometry: SonarGeometry) -> float:
    """Beam spacing in radians (``fov / n_beams``)."""
    return geometry.azimuth_fov / geometry.n_beams


__all__ = [
    "angular_pixels",
    "beam_table",
    "cartesian_column_sign",
    "cartesian_to_polar",
    "cartesian_to_polar_maps",
    "fan_mask",
    "oasis_cart2pol",
    "oasis_cart2pol_index",
    "oasis_pol2cart",
    "oasis_pol2cart_maps",
    "polar_to_cartesian",
    "polar_to_cartesian_maps",
    "range_table",
    "remap_bilinear",
    "to_polar",
]
