"""``reference`` carving mode: the published OASIS implementation, decision for decision,
vectorized (``shared/data/oasis_tank/README.md``, "The OASIS acoustic carving algorithm").

Per used frame:

1. mirror the stored cartesian image left-right, convert it to polar with the published
   nearest-neighbour map (:func:`~sonar_mast3r.acoustic.geometry.oasis_cart2pol`), z-score
   threshold it (:func:`~sonar_mast3r.acoustic.preprocess.zscore_threshold`), map it back with
   OpenCV's bilinear remap on the published float32 maps; only pixels exactly 255 count;
2. zero-pad to a multiple of the block size and max-pool (40 x 73 for 10 px blocks), flip
   top-bottom and left-right;
3. move the sonar-frame voxel *template* (a lattice with voxel spacing, strict FOV / range
   tests, computed once) to the world, floor-snap it to grid indices, keep in-grid points
   (duplicates kept: they count twice), and project each snapped voxel centre back into the
   image with ``row = floor(r cos(theta) / v)``, ``col = floor(r sin(theta) / v + W_d / 2)``;
4. ``obs += 1`` per point, ``occ += 1`` where the pixel is 255 (indices past the image end
   count as observed only; negative ones wrap around, as Python indexing does).

Counts are accumulated with ``index_add_`` (duplicates add up) for a batch of frames at once.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (torch convention)

from sonar_mast3r.acoustic.geometry import oasis_cart2pol, oasis_pol2cart
from sonar_mast3r.acoustic.preprocess import zscore_threshold
from sonar_mast3r.io.sonar import SonarGeometry


def oasis_template(geometry: SonarGeometry, voxel_size: float, downsample: int) -> np.ndarray:
    """The published sonar-frame voxel template, float64 (N, 3).

    ``r_ref = voxel * (n_ranges // downsample)``; a lattice of spacing ``voxel`` with
    x in ``[0, r_ref)``, y and z symmetric about 0 up to (not including)
    ``r_ref sin(fov / 2)`` and ``r_ref cos(aperture / 2)`` (sic); kept where
    ``|azimuth| < fov/2``, ``|elevation| < aperture/2`` and ``min_range < |p| < r_ref``.
    """
    v = voxel_size
    r_ref = v * (geometry.n_ranges // downsample)
    y_ref = r_ref * math.cos(math.pi / 2 - geometry.azimuth_fov / 2)
    z_ref = r_ref * math.sin(math.pi / 2 - geometry.elevation_aperture / 2)
    x = np.arange(0, r_ref, v)
    y = np.arange(0, y_ref, v)
    z = np.arange(0, z_ref, v)
    y = np.concatenate((-y[1:][::-1], y))
    z = np.concatenate((-z[1:][::-1], z))
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij")
    h = np.sqrt(X**2 + Y**2)
    d = np.sqrt(X**2 + Y**2 + Z**2)
    keep = (
        (np.abs(np.arctan2(Y, X)) < geometry.azimuth_fov / 2)
        & (np.abs(np.arctan2(Z, h)) < geometry.elevation_aperture / 2)
        & (d < r_ref)
        & (d > geometry.min_range)
    )
    return np.stack((X[keep], Y[keep], Z[keep]), -1)


def oasis_projection_images(
    images: list[np.ndarray] | np.ndarray, geometry: SonarGeometry, downsample: int, preprocess
) -> torch.Tensor:
    """Steps 1-2 for stored cartesian uint8 frames (B, H, W): the flipped, max-pooled
    projection images ``P`` (B, ceil(H/k), ceil(W/k)) as uint8 on the CPU."""
    stack = np.ascontiguousarray(np.stack(images)[:, :, ::-1])  # mirror, as the loader does
    polar = oasis_cart2pol(torch.from_numpy(stack), geometry)
    binary = (zscore_threshold(polar, preprocess).to(torch.uint8) * 255).numpy()
    cart = torch.from_numpy(oasis_pol2cart(binary, geometry))
    k = downsample
    h, w = cart.shape[1:]
    padded = F.pad(cart, (0, (-w) % k, 0, (-h) % k))  # zeros at bottom / right
    pooled = F.max_pool2d(padded[:, None].float(), k, k)[:, 0].to(torch.uint8)
    return torch.flip(pooled, (1, 2))


class ReferenceCarver:
    """Vectorized published OASIS carving on a fixed grid (see module docstring)."""

    def __init__(self, config, geometry: SonarGeometry, spec, device: torch.device) -> None:
        if geometry.layout != "cartesian":
            from sonar_mast3r.errors import ConfigError

            raise ConfigError(
                "reference mode reproduces OASIS on cartesian fan images; this dataset stores "
                f"{geometry.layout} frames (use --mode exact)"
            )
        self.config = config
        self.geometry = geometry
        self.spec = spec
        self.device = device
        self.downsample = round(spec.voxel_size / geometry.range_resolution)
        self.template = torch.as_tensor(
            oasis_template(geometry, spec.voxel_size, self.downsample), device=device
        )
        self.extra = {"template_points": int(self.template.shape[0])}

    def run(self, images, poses: np.ndarray, *, progress: bool = False):
        """Carve frames; returns int32 obs, occ counts (X, Y, Z) on the device."""
        from sonar_mast3r.acoustic._progress import batches

        dev = self.device
        shape = self.spec.shape
        n_vox = int(np.prod(shape))
        obs = torch.zeros(n_vox, dtype=torch.int32, device=dev)
        occ = torch.zeros(n_vox, dtype=torch.int32, device=dev)
        origin = torch.as_tensor(self.spec.origin, device=dev)
        v = self.spec.voxel_size
        dims = torch.as_tensor(shape, device=dev)
        tpl = self.template
        for sl in batches(len(images), self.config.batch_frames, progress, "reference carving"):
            P = oasis_projection_images(
                images[sl], self.geometry, self.downsample, self.config.preprocess
            )
            P = P.to(dev)
            _, ph, pw = P.shape
            T = torch.as_tensor(poses[sl], device=dev)
            # template -> world (homogeneous product, as published), floor-snap to the grid
            pw_ = torch.einsum("bij,nj->bni", T[:, :3, :3], tpl) + T[:, None, :3, 3]
            idx = torch.floor((pw_ - origin) / v).to(torch.int64)
            inside = ((idx >= 0) & (idx < dims)).all(-1)
            centre = (idx.to(torch.float64) + 0.5) * v + origin
            Tinv = torch.linalg.inv(T)
            s_all = torch.einsum("bij,bnj->bni", Tinv[:, :3, :3], centre) + Tinv[:, None, :3, 3]
            fr, pt = inside.nonzero(as_tuple=True)
            vid = idx[fr, pt]
            s = s_all[fr, pt]
            r = torch.sqrt(s[:, 0] ** 2 + s[:, 1] ** 2 + s[:, 2] ** 2)
            theta = torch.atan2(s[:, 1], s[:, 0])
            row = torch.floor(r * torch.cos(theta) / v).to(torch.int64)
            col = torch.floor(r * torch.sin(theta) / v + pw / 2).to(torch.int64)
            lookup = (row < ph) & (col < pw)  # published: past the end -> observed only
            row = torch.where(row < 0, row + ph, row)  # negative indices wrap (Python)
            col = torch.where(col < 0, col + pw, col)
            lookup &= (row >= 0) & (col >= 0)
            flat_px = (fr * ph + row.clamp(0, ph - 1)) * pw + col.clamp(0, pw - 1)
            hit = (P.reshape(-1)[flat_px] == 255) & lookup
            flat = (vid[:, 0] * shape[1] + vid[:, 1]) * shape[2] + vid[:, 2]
            obs.index_add_(0, flat, torch.ones_like(flat, dtype=torch.int32))
            occ.index_add_(0, flat[hit], torch.ones(int(hit.sum()), dtype=torch.int32, device=dev))
        return obs.reshape(shape), occ.reshape(shape)
