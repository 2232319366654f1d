"""Turbid-water optics: NTU -> inherent optical properties and the single-scattering image
model with artificial light (spec sections 2.1-2.3).

Bands are ordered (R, G, B). Coefficients are per metre. Camera-frame geometry: lamps at
``LampConfig.offsets_m`` beside the lens, pointing along the optical axis (+z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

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


def hg_phase(cos_theta: torch.Tensor, g: float) -> torch.Tensor:
    """Henyey-Greenstein phase function (1/sr), normalised over the sphere."""
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_theta).clamp_min(1e-12) ** 1.5)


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

    table: torch.Tensor
    """(1, 3, R, Hc, Wc) radiance for ranges log-spaced in [r0, r1]."""
    r0: float
    r1: float
    width: int
    height: int

    def sample(self, depth: torch.Tensor) -> torch.Tensor:
        """Backscatter (H, W, 3) accumulated up to the ray length ``depth`` (H, W)."""
        H, W = depth.shape
        dev, dt = depth.device, self.table.dtype
        v, u = torch.meshgrid(
            torch.linspace(-1, 1, H, device=dev, dtype=dt),
            torch.linspace(-1, 1, W, device=dev, dtype=dt),
            indexing="ij",
        )
        z = depth.to(dt).clamp(self.r0, self.r1)
        q = (torch.log(z) - math.log(self.r0)) / (math.log(self.r1) - math.log(self.r0)) * 2 - 1
        grid = torch.stack((u, v, q), -1)[None, None]
        out = F.grid_sample(self.table, grid, mode="bilinear", align_corners=True)
        return out[0, :, 0].permute(1, 2, 0)


def backscatter_lut(
    camera, iop: WaterIOP, lamp: LampConfig, optics: OpticsConfig, device="cpu"
) -> BackscatterLUT:
    """Integrate ``b p(theta) E_lamp(s) exp(-c s) ds`` along coarse pixel rays (spec 2.1)."""
    Wc, Hc = optics.backscatter_lut_grid
    R = optics.backscatter_lut_ranges
    r0, r1 = 0.02, 3.0
    dt = torch.float32
    us = torch.linspace(0, camera.width - 1, Wc, dtype=dt, device=device)
    vs = torch.linspace(0, camera.height - 1, Hc, dtype=dt, device=device)
    vv, uu = torch.meshgrid(vs, us, indexing="ij")
    rays = camera.unproject(torch.stack((uu, vv), -1))  # (Hc, Wc, 3)
    s = torch.cat([torch.zeros(1), torch.logspace(math.log10(0.002), math.log10(r1), 384)]).to(
        device=device, dtype=dt
    )
    pts = rays[None] * s[:, None, None, None]  # (S, Hc, Wc, 3)
    b = torch.as_tensor(iop.b, dtype=dt, device=device)
    c = torch.as_tensor(iop.c, dtype=dt, device=device)
    rgb = torch.as_tensor(lamp.rgb, dtype=dt, device=device)
    c_ill = torch.as_tensor(iop.c_ill, dtype=dt, device=device)
    integrand = torch.zeros((*pts.shape[:-1], 3), dtype=dt, device=device)
    for off in lamp.offsets_m:
        w = pts - torch.as_tensor(off, dtype=dt, device=device)
        r = w.norm(dim=-1).clamp_min(1e-6)
        pattern = (w[..., 2] / r).clamp_min(0.0) ** lamp.beam_exponent
        cos_s = -(w * rays[None]).sum(-1) / r  # light direction . (towards the camera)
        phase = hg_phase(cos_s, iop.g)
        e = (pattern * phase / (r * r))[..., None] * rgb * torch.exp(-c_ill * r[..., None])
        integrand = integrand + e
    integrand = integrand * b * torch.exp(-c * s[:, None, None, None])
    ds = (s[1:] - s[:-1])[:, None, None, None]
    cum = torch.cat(
        [
            torch.zeros_like(integrand[:1]),
            torch.cumsum(0.5 * (integrand[1:] + integrand[:-1]) * ds, 0),
        ]
    )
    rq = torch.logspace(math.log10(r0), math.log10(r1), R, dtype=torch.float64).numpy()
    idx = np.clip(np.searchsorted(s.cpu().numpy(), rq) - 1, 0, len(s) - 2)
    s_np = s.cpu().numpy()
    frac = torch.as_tensor((rq - s_np[idx]) / (s_np[idx + 1] - s_np[idx]), dtype=dt, device=device)
    idx_t = torch.as_tensor(idx, device=device)
    tab = cum[idx_t] * (1 - frac[:, None, None, None]) + cum[idx_t + 1] * frac[:, None, None, None]
    table = tab.permute(3, 0, 1, 2)[None].contiguous()  # (1, 3, R, Hc, Wc)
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
    k = np.clip(np.interp(z, slabs, np.arange(len(slabs))), 0, len(slabs) - 1)
    lo = np.floor(k).astype(int)
    hi = np.minimum(lo + 1, len(slabs) - 1)
    w = (k - lo)[..., None]
    stack = np.stack(blurred)  # (S, H, W, 3)
    rows, cols = np.indices(z.shape)
    halo = stack[lo, rows, cols] * (1 - w) + stack[hi, rows, cols] * w
    a, b, c = iop.a, iop.b, iop.c
    frac = np.exp(-(a + (1 - optics.eta) * b) * z[..., None]) - np.exp(-c * z[..., None])
    return (halo * np.clip(frac, 0, None)).astype(np.float32)
