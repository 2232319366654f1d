"""Turbid-water optics: NTU -> inherent optical properties and the single-scattering image
model with artificial light (spec sections 2.1-2.3).

Bands are ordered (R, G, B). Coefficients are per metre. Camera-frame geometry: lamps at
``LampConfig.offsets_m`` beside the lens, pointing along the optical axis (+z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sonar_mast3r.sim.config import AmbientConfig, LampConfig, OpticsConfig, WaterConfig


@dataclass(frozen=True)
class WaterIOP:
    """Per-band inherent optical properties (3,) each, in 1/m (spec section 2.2)."""

    ntu: float
    a: np.ndarray
    b: np.ndarray
    bb: np.ndarray
    c: np.ndarray
    c_ill: np.ndarray
    """Attenuation of the lamp path ``a + (1 - eta) b`` (forward scatter stays in the beam)."""
    g: float

    def to_dict(self) -> dict:
        return {
            "ntu": self.ntu,
            **{k: getattr(self, k).round(6).tolist() for k in ("a", "b", "bb", "c", "c_ill")},
        }


def water_iop(ntu: float, water: WaterConfig, optics: OpticsConfig) -> WaterIOP:
    """NTU -> (a, b, b_b, c) per band: ``b_p = kappa_b NTU (lambda/550)^-gamma``, mineral
    absorption from the suspended mass, pure-water absorption and scattering (spec 2.2)."""
    lam = np.asarray(optics.bands_nm, dtype=np.float64)
    bp = water.kappa_b * ntu * (lam / 550.0) ** (-water.gamma)
    spm = water.kappa_b * ntu / water.bstar_p  # g/m^3
    ap = water.astar_nap443 * spm * np.exp(-water.s_nap * (lam - 443.0))
    a = np.asarray(water.a_w, dtype=np.float64) + ap
    b = 0.0022 * (lam / 500.0) ** (-4.32) + bp
    c = a + b
    return WaterIOP(
        ntu=float(ntu),
        a=a,
        b=b,
        bb=water.bb_ratio * bp,
        c=c,
        c_ill=a + (1.0 - optics.eta) * b,
        g=water.hg_g,
    )


def hg_phase(cos_theta: np.ndarray, g: float) -> np.ndarray:
    """Henyey-Greenstein phase function (1/sr), normalised over the sphere."""
    return (1 - g * g) / (4 * math.pi * np.maximum(1 + g * g - 2 * g * cos_theta, 1e-12) ** 1.5)


def lamp_irradiance(
    points: np.ndarray, normals: np.ndarray | None, iop: WaterIOP, lamp: LampConfig
) -> np.ndarray:
    """Irradiance (..., 3) float32 at camera-frame ``points`` (..., 3) from the lamps (spec
    2.1): ``sum_L I P(psi) max(0, n.l) exp(-c_ill r) / r^2``; ``normals=None``: facing the lamp.

    NumPy (float32) rather than torch: per-frame arrays are small and torch's thread pool
    loses badly on a loaded 2-core machine.
    """
    points = np.asarray(points, dtype=np.float32)
    out = np.zeros((*points.shape[:-1], 3), np.float32)
    rgb = np.asarray(lamp.rgb, np.float32)
    c_ill = np.asarray(iop.c_ill, np.float32)
    for off in lamp.offsets_m:  # two lamps, not a pixel loop
        w = points - np.asarray(off, np.float32)
        r = np.maximum(np.sqrt(np.einsum("...i,...i->...", w, w)), 1e-6)
        cos_psi = np.maximum(w[..., 2] / r, 0.0)
        geom = cos_psi**lamp.beam_exponent / (r * r)
        if normals is not None:
            geom *= np.maximum(-np.einsum("...i,...i->...", normals, w) / r, 0.0)
        out += geom[..., None] * rgb * np.exp(-c_ill * r[..., None])
    return out


@dataclass(eq=False)
class BackscatterLUT:
    """Lamp backscatter radiance B(pixel, z) on a coarse pixel grid (spec 2.1)."""

    table: np.ndarray
    """(Hc, Wc, R, 3) float32 radiance for ranges log-spaced in [r0, r1]."""
    r0: float
    r1: float
    width: int
    height: int

    def __post_init__(self) -> None:
        Hc, Wc, R, _ = self.table.shape
        # static per-pixel bilinear weights onto the coarse grid (grid nodes span the image)
        fu = np.arange(self.width) * (Wc - 1) / max(self.width - 1, 1)
        fv = np.arange(self.height) * (Hc - 1) / max(self.height - 1, 1)
        iu = np.minimum(fu.astype(np.int64), Wc - 2)
        iv = np.minimum(fv.astype(np.int64), Hc - 2)
        au, av = (fu - iu).astype(np.float32), (fv - iv).astype(np.float32)
        base = (iv[:, None] * Wc + iu[None, :]) * R
        self._corners = [
            (base, (1 - av)[:, None] * (1 - au)[None, :]),
            (base + R, (1 - av)[:, None] * au[None, :]),
            (base + Wc * R, av[:, None] * (1 - au)[None, :]),
            (base + (Wc + 1) * R, av[:, None] * au[None, :]),
        ]
        self._flat = self.table.reshape(-1, 3)

    def sample(self, depth: np.ndarray) -> np.ndarray:
        """Backscatter (H, W, 3) float32 accumulated up to the ray length ``depth`` (H, W)."""
        R = self.table.shape[2]
        z = np.clip(np.nan_to_num(depth, nan=self.r1, posinf=self.r1), self.r0, self.r1)
        q = (np.log(z) - math.log(self.r0)) / (math.log(self.r1) - math.log(self.r0)) * (R - 1)
        k = np.minimum(q.astype(np.int64), R - 2)
        f = (q - k).astype(np.float32)[..., None]
        out = np.zeros((*depth.shape, 3), np.float32)
        for base, w in self._corners:  # four spatial corners x two ranges
            idx = base + k
            out += w[..., None] * (self._flat[idx] * (1 - f) + self._flat[idx + 1] * f)
        return out


def backscatter_lut(
    camera, iop: WaterIOP, lamp: LampConfig, optics: OpticsConfig, n_steps: int = 160
) -> BackscatterLUT:
    """Integrate ``b p(theta) E_lamp(s) exp(-c s) ds`` along coarse pixel rays (spec 2.1),
    trapezoid rule on ``n_steps`` log-spaced distances, then sampled at the LUT ranges."""
    import torch

    Wc, Hc = optics.backscatter_lut_grid
    R = optics.backscatter_lut_ranges
    r0, r1 = 0.02, 3.0
    us = np.linspace(0, camera.width - 1, Wc)
    vs = np.linspace(0, camera.height - 1, Hc)
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    uv = torch.from_numpy(np.stack((uu, vv), -1))
    rays = camera.unproject(uv).numpy().astype(np.float32)  # (Hc, Wc, 3)
    s = np.concatenate([[0.0], np.geomspace(0.002, r1, n_steps)]).astype(np.float32)
    pts = rays[None] * s[:, None, None, None]  # (S, Hc, Wc, 3)
    rgb = np.asarray(lamp.rgb, np.float32)
    c_ill = np.asarray(iop.c_ill, np.float32)
    integrand = np.zeros((*pts.shape[:-1], 3), np.float32)
    for off in lamp.offsets_m:  # two lamps
        w = pts - np.asarray(off, np.float32)
        r = np.maximum(np.linalg.norm(w, axis=-1), 1e-6)
        pattern = np.maximum(w[..., 2] / r, 0.0) ** lamp.beam_exponent
        cos_s = -np.einsum("shwk,hwk->shw", w, rays) / r  # light direction . (to the camera)
        phase = hg_phase(cos_s, iop.g)
        integrand += (pattern * phase / (r * r))[..., None] * rgb * np.exp(-c_ill * r[..., None])
    integrand *= np.asarray(iop.b, np.float32) * np.exp(
        -np.asarray(iop.c, np.float32) * s[:, None, None, None]
    )
    ds = (s[1:] - s[:-1])[:, None, None, None]
    cum = np.concatenate(
        [np.zeros_like(integrand[:1]), np.cumsum(0.5 * (integrand[1:] + integrand[:-1]) * ds, 0)]
    )
    rq = np.geomspace(r0, r1, R)
    idx = np.clip(np.searchsorted(s, rq) - 1, 0, len(s) - 2)
    frac = ((rq - s[idx]) / (s[idx + 1] - s[idx])).astype(np.float32)[:, None, None, None]
    tab = cum[idx] * (1 - frac) + cum[idx + 1] * frac  # (R, Hc, Wc, 3)
    table = np.ascontiguousarray(tab.transpose(1, 2, 0, 3))  # (Hc, Wc, R, 3)
    return BackscatterLUT(table, r0, r1, camera.width, camera.height)


def ambient_kd(iop: WaterIOP, ambient: AmbientConfig) -> np.ndarray:
    """Diffuse attenuation of downwelling light (Kirk's IOP relation, spec 2.1)."""
    mu0 = ambient.mu0
    return np.sqrt(iop.a**2 + (0.425 * mu0 - 0.19) * iop.a * iop.b) / mu0


def forward_scatter(
    J: np.ndarray, depth: np.ndarray, iop: WaterIOP, optics: OpticsConfig, focal_px: float
) -> np.ndarray:
    """Forward-scatter halo (H, W, 3) of surface radiance ``J`` (spec 2.1): Gaussian blur
    with ``sigma(z) = theta_fs / sqrt(3) sqrt(max(1, b z))`` over depth slabs, times the
    scattered-but-retained fraction ``exp(-(a + (1 - eta) b) z) - exp(-c z)``."""
    import cv2

    z = np.nan_to_num(depth, nan=optics.fs_slabs_m[-1]).astype(np.float32)
    slabs = np.asarray(optics.fs_slabs_m, dtype=np.float32)
    b_g = float(iop.b[1])
    blurred = []
    for zs in slabs:  # a few slabs, not a pixel loop
        sigma = optics.theta_fs / math.sqrt(3) * math.sqrt(max(1.0, b_g * zs)) * focal_px
        blurred.append(cv2.GaussianBlur(J, (0, 0), sigmaX=max(sigma, 0.3)) if sigma > 0.3 else J)
    # hat-function weights of each slab at the pixel's depth (linear between slabs)
    k = np.interp(z, slabs, np.arange(len(slabs), dtype=np.float32)).astype(np.float32)
    halo = np.zeros_like(J)
    for i, blur in enumerate(blurred):
        w = np.maximum(0.0, 1.0 - np.abs(k - i))
        halo += w[..., None] * blur
    a, b, c = iop.a, iop.b, iop.c
    frac = np.exp(-(a + (1 - optics.eta) * b) * z[..., None]) - np.exp(-c * z[..., None])
    return (halo * np.clip(frac, 0, None)).astype(np.float32)
