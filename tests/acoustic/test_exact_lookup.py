"""Exact-mode internals: the footprint-dilated lookup images against a brute-force dilation,
and block sizes / sub-block splitting that must not change any count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.acoustic.carve import CarveConfig, GridSpec
from sonar_mast3r.acoustic.exact import ExactCarver
from sonar_mast3r.acoustic.preprocess import row_thresholds
from sonar_mast3r.io.sonar import SonarGeometry

GEOM = SonarGeometry(n_ranges=200, n_beams=128, max_range=2.0)


def brute_force(carver: ExactCarver, images: np.ndarray) -> np.ndarray:
    """(B, R, Nc) bool: thresholded returns (row_thresholds), beams max-pooled by sb, then
    OR over rows r +- hr and beams c +- w(r) (zeros outside), one row at a time."""
    polar = torch.from_numpy(images)
    thr, gate = row_thresholds(polar, carver.config.preprocess)
    ret = ((polar.double() >= thr.double()[..., None]) & gate[..., None]).numpy()
    sb = carver.sb
    ret = ret.reshape(*ret.shape[:2], -1, sb).any(-1)
    _, R, nc = ret.shape
    widths = np.zeros(R, int)
    for a, b, w in carver._runs:
        widths[a:b] = w
    out = np.zeros_like(ret)
    for r in range(carver._first_row, R):
        rows = ret[:, max(0, r - carver.hr) : r + carver.hr + 1].any(1)  # (B, nc)
        w = widths[r]
        padded = np.pad(rows, ((0, 0), (w, w)))
        out[:, r] = np.stack([padded[:, c : c + 2 * w + 1].any(1) for c in range(nc)], 1)
    return out


def flat_lookup(carver: ExactCarver, images: np.ndarray) -> np.ndarray:
    """The carver's lookup table as (B, R, Nc) bool (frames unpacked from their bits: bit
    f % 8 of byte [r, f // 8, c])."""
    flat = carver.lookup_images(list(images)).numpy()
    packed = flat.reshape(carver.R, -(-len(images) // 8), carver.Nc)
    bits = np.unpackbits(packed, axis=1, count=len(images), bitorder="little")
    return bits.transpose(1, 0, 2).astype(bool)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("voxel,scale", [(0.05, 0.5), (0.1, 1.5), (0.02, 2.0)])
def test_lookup_matches_brute_force(dtype, voxel, scale):
    rng = np.random.default_rng(7)
    images = rng.gamma(2.0, 12.0, (3, GEOM.n_ranges, GEOM.n_beams))
    # a few bright arcs and spots so that rows pass the gate and windows overlap
    images[:, 60:63, 20:90] += 150
    images[:, 120, ::17] += 200
    images[2, 150:152] += 120
    images = images.clip(0, 255)
    images = images.astype(np.uint8) if dtype == np.uint8 else images.astype(np.float32)
    cfg = CarveConfig(voxel_size=voxel, footprint_scale=scale)
    spec = GridSpec(np.zeros(3), voxel, (4, 4, 4))
    carver = ExactCarver(cfg, GEOM, spec, torch.device("cpu"))
    got = flat_lookup(carver, images)
    want = brute_force(carver, images)
    rows = slice(carver._first_row, None)
    assert want[:, rows].mean() > 0.02
    np.testing.assert_array_equal(got[:, rows], want[:, rows])
    # a second, shorter batch reuses no stale state
    got2 = flat_lookup(carver, images[:2])
    np.testing.assert_array_equal(got2[:, rows], want[:2, rows])
    # 11 frames: two bytes of frame bits per pixel, the second one partly used
    order = [0, 1, 2, 2, 0, 1, 1, 2, 0, 2, 1]
    got11 = flat_lookup(carver, images[order])
    np.testing.assert_array_equal(got11[:, rows], want[order][:, rows])


def test_counts_do_not_depend_on_blocks(monkeypatch):
    """Blocks of edge 8 and 4 split into sub-blocks of 4 and 2; edge 7 is not split: the
    counts are the same."""
    import sonar_mast3r.acoustic.exact as exact
    from sonar_mast3r.acoustic.carve import carve
    from tests.acoustic.test_carve_synthetic import floor_pass

    ac = floor_pass(5)
    cfg = CarveConfig(voxel_size=0.025, grid_origin=[-1.0, -1.0, -0.5], grid_size=[2.0, 2.0, 1.0])
    grids = []
    for k in (8, 4, 7):
        monkeypatch.setattr(exact, "block_size_for", lambda shape, v, k=k: k)
        grids.append(carve(ac, cfg).grid)
    ref = grids[0]
    assert ref.obs_count.sum() > 10_000 and ref.occ_count.sum() > 100
    for got in grids[1:]:
        np.testing.assert_array_equal(got.obs_count, ref.obs_count)
        np.testing.assert_array_equal(got.occ_count, ref.occ_count)
