"""Imaging-sonar image formation: Oculus M3000d at 1.2 MHz (spec section 4).

Per ping: fan rays over beams x azimuth sub-rays x elevation rays (1.5x the nominal aperture),
first hits, per-ray echo power (elevation/azimuth beam pattern, Lambert + specular backscatter,
spreading and absorption), footprint splatting into sub-scatterers, coherent phasor summation
per (beam, range bin) with geometry-tied phases (speckle that is stable for a static sonar),
range PSF, azimuth main lobe + side-lobes, K-distributed texture, Rayleigh electronic noise,
near-field ring-down, TVG, gamma and 8-bit output. Turbidity does not enter (spec 4.9).

Sonar frame: x boresight, y across the fan (azimuth = atan2(y, x)), z across the elevation
aperture (elevation = atan2(z, hypot(x, y))). Output: polar (n_ranges, n_beams), row 0 nearest.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sonar_mast3r.io.sonar import SonarGeometry
from sonar_mast3r.sim.config import SimConfig, SonarConfig
from sonar_mast3r.sim.raycast import RayCaster
from sonar_mast3r.sim.scene import MATERIAL_NAMES, MATERIALS, SURFACE_ID, Scene


def make_geometry(cfg: SonarConfig) -> SonarGeometry:
    """The dataset's :class:`SonarGeometry` (polar layout) for a sonar configuration."""
    return SonarGeometry(
        min_range=cfg.min_range_m,
        max_range=cfg.max_range_m,
        n_beams=cfg.n_beams,
        n_ranges=cfg.n_ranges,
        azimuth_fov=math.radians(cfg.hfov_deg),
        elevation_aperture=math.radians(cfg.vfov_deg),
        layout="polar",
        frequency_hz=cfg.freq_hz,
    )


@dataclass(eq=False)
class CleanPing:
    """Noise-free result of one ping, all (n_ranges, n_beams) float32."""

    intensity: np.ndarray
    """Coherent intensity after range PSF, beam pattern and TVG (speckle included)."""
    object_fraction: np.ndarray
    """Fraction of echo energy from objects (vs floor/wall) per cell."""
    elevation: np.ndarray
    """Energy-weighted mean elevation (rad) of the contributing rays; NaN where empty."""


def _hash_phase(q: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """Uniform phase in [0, 2 pi) from integer lattice coordinates (N, 3) and a salt (N,)."""
    h = (
        (q[:, 0].astype(np.uint64) * np.uint64(73856093))
        ^ (q[:, 1].astype(np.uint64) * np.uint64(19349663))
        ^ (q[:, 2].astype(np.uint64) * np.uint64(83492791))
        ^ (salt.astype(np.uint64) * np.uint64(2654435761))
    )
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) * (2 * math.pi / 0x1000000)


class SonarRenderer:
    """Renders sonar pings of a scene (see module docstring)."""

    def __init__(self, scene: Scene, caster: RayCaster, cfg: SimConfig) -> None:
        self.scene = scene
        self.caster = caster
        self.cfg = cfg
        sc = cfg.sonar
        self.geometry = make_geometry(sc)
        nb, na, ne = sc.n_beams, sc.az_subrays, sc.el_rays
        beams = self.geometry.beam_angles()
        dtheta = math.radians(sc.hfov_deg) / nb
        sub = (np.arange(na) + 0.5) / na - 0.5
        span = math.radians(sc.el_span_deg)
        self.d_el = span / ne
        phi = (np.arange(ne) + 0.5) * self.d_el - span / 2
        B, A, E = np.meshgrid(np.arange(nb), sub, phi, indexing="ij")
        theta = beams[B] + A * dtheta
        self.beam = B.ravel().astype(np.int64)
        self.phi = E.ravel()
        self.dirs = np.stack(
            [np.cos(E) * np.cos(theta), np.cos(E) * np.sin(theta), np.sin(E)], -1
        ).reshape(-1, 3)
        el3 = math.radians(sc.vfov_deg) / 2
        w_el = 2.0 ** (-((self.phi / el3) ** 2))
        fwhm = math.radians(sc.az_beamwidth_deg)
        w_az = 2.0 ** (-((A.ravel() * dtheta / (fwhm / 2)) ** 2))
        d_omega = self.d_el * dtheta / na * np.cos(self.phi)
        self.ray_weight = (w_el * w_az * d_omega).astype(np.float64)
        self.dr = self.geometry.range_resolution
        self.k_a = 2 * math.pi * sc.freq_hz / sc.sound_speed
        self.alpha_np = sc.absorption_db_m / (20 * math.log10(math.e))  # amplitude, nepers/m
        self.mu = np.array([10 ** (MATERIALS[m]["mu_db"] / 10) for m in MATERIAL_NAMES])
        self.spec = np.array([MATERIALS[m]["spec"] for m in MATERIAL_NAMES])
        self.az_kernel = self._azimuth_kernel()
        sig = max(sc.range_psf_bins, 1e-3)
        half = max(1, math.ceil(3 * sig))
        rk = np.exp(-0.5 * (np.arange(-half, half + 1) / sig) ** 2)
        self._range_kernel = rk / rk.sum()
        r = self.geometry.ranges()
        self.tvg = (r**2 * np.exp(4 * self.alpha_np * r)).astype(np.float64)
        # the "device": fixed per seed (as 32 bits, like scene.stream)
        dev = np.random.default_rng([int(cfg.seed) & 0xFFFFFFFF, 104729])
        self.nf_gain = 1.0 + 0.3 * dev.uniform(-1, 1, nb)
        self.I_ref = self._calibrate()

    # ------------------------------------------------------------------ kernels

    def _azimuth_kernel(self) -> np.ndarray:
        sc = self.cfg.sonar
        dtheta = math.radians(sc.hfov_deg) / sc.n_beams
        half = math.ceil(math.radians(sc.sidelobe_span_deg) / dtheta)
        x = np.arange(-half, half + 1) * dtheta
        fwhm = math.radians(sc.az_beamwidth_deg)
        main = np.exp(-4 * math.log(2) * (x / fwhm) ** 2)
        side = 10 ** (sc.sidelobe_db / 10) * np.sinc(x / fwhm) ** 2
        side[np.abs(x) < fwhm] = 0.0
        k = main + side
        return k / k.sum()

    def _calibrate(self) -> float:
        """I_ref so a flat sediment floor 1 m away reads ``floor_level_at_1m`` (spec 4.4.7)."""
        import trimesh

        plane = trimesh.creation.box(extents=(8, 8, 0.01)).apply_translation((0, 0, -0.555))
        caster = RayCaster([plane])
        T = np.eye(4)
        c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
        # sonar 0.555 m above a plane, boresight pitched 30 deg down, fan level (world z up)
        T[:3, :3] = np.stack([[c, 0, -s], [0, -1, 0], np.cross([c, 0, -s], [0, -1, 0])], 1)
        hits = caster.cast(np.zeros(3), self.dirs @ T[:3, :3].T)
        mat = np.full(len(hits.t), MATERIAL_NAMES.index("sediment"))
        P, r, _ = self._ray_power(hits, caster.normals(hits), self.dirs @ T[:3, :3].T, mat)
        nb, nr = self.cfg.sonar.n_beams, self.cfg.sonar.n_ranges
        ok = np.isfinite(r) & (r < self.geometry.max_range)
        idx = self.beam[ok] * nr + np.floor(r[ok] / self.dr).astype(np.int64)
        inc = np.bincount(idx, weights=P[ok], minlength=nb * nr).reshape(nb, nr).T
        inc = self._blur(inc) * self.tvg[:, None]
        p = min(int(1.0 / self.dr), nr - 1)
        lvl = float(np.median(inc[p - 2 : p + 3, nb // 2 - 20 : nb // 2 + 20]))
        target = (self.cfg.sonar.floor_level_at_1m / 255.0) ** (1 / self.cfg.sonar.gamma)
        return max(lvl, 1e-30) / target

    def _blur(self, inten: np.ndarray) -> np.ndarray:
        """Range PSF (Gaussian along rows) then the azimuth beam pattern (along columns)."""
        import cv2

        k = self._range_kernel
        out = cv2.sepFilter2D(
            inten.astype(np.float32),
            -1,
            self.az_kernel.astype(np.float32),
            k.astype(np.float32),
            borderType=cv2.BORDER_CONSTANT,
        )
        return out.astype(np.float64)

    # ------------------------------------------------------------------ physics

    def _ray_power(self, hits, normals, dirs, material):
        """Per-ray echo power, range and incidence angle (spec 4.3)."""
        sc = self.cfg.sonar
        ok = hits.hit
        r = np.where(ok, hits.t, np.inf).astype(np.float64)
        cos_a = np.clip(np.abs(np.einsum("ij,ij->i", normals, dirs)), 1e-3, 1.0)
        alpha = np.arccos(cos_a)
        mu = self.mu[material]
        sig = mu * cos_a**sc.cos_exponent + self.spec[material] * mu * np.exp(
            -(alpha**2) / (2 * math.radians(4.0) ** 2)
        )
        rr = np.where(ok, r, 1.0)
        P = self.ray_weight * sig / rr**2 * np.exp(-4 * self.alpha_np * rr)
        return np.where(ok, P, 0.0), r, alpha

    def clean(self, T_WS: np.ndarray) -> CleanPing:
        """Noise-free coherent ping from sonar pose ``T_WS`` (4, 4)."""
        sc = self.cfg.sonar
        nb, nr = sc.n_beams, sc.n_ranges
        R = T_WS[:3, :3]
        d = (self.dirs @ R.T).astype(np.float32)
        hits = self.caster.cast(T_WS[:3, 3], d)
        ok = hits.hit.copy()
        geom = np.where(ok, hits.geom, 0)
        inst = self.scene.mesh_instance[geom]
        ok &= inst != SURFACE_ID
        hits.geom = np.where(ok, hits.geom, -1)
        material = np.where(ok, self.scene.mesh_material[geom], 0)
        normals = self.caster.normals(hits)
        P, r, alpha = self._ray_power(hits, normals, d, material)
        sel = ok & (r < sc.max_range_m + 0.05)
        P, r, alpha = P[sel], r[sel], alpha[sel]
        beam, phi, is_obj = self.beam[sel], self.phi[sel], inst[sel] >= 2
        X = T_WS[:3, 3] + d[sel] * r[:, None]
        # footprint splatting: S sub-scatterers over the ray's range extent (spec 4.2)
        S = sc.splat
        dr_fp = np.minimum(r * self.d_el * np.tan(alpha), 10 * self.dr)
        off = ((np.arange(S) + 0.5) / S - 0.5)[None, :]
        rs = (r[:, None] + off * dr_fp[:, None]).ravel()
        q = np.floor(X / 5e-4).astype(np.int64)
        phase0 = _hash_phase(
            np.repeat(q, S, 0), np.tile(np.arange(S), len(r)) + 16 * np.repeat(material[sel], S)
        )
        amp = np.sqrt(np.repeat(P / S, S))
        ph = 2 * self.k_a * rs + phase0
        b = np.repeat(beam, S)
        pbin = np.floor(rs / self.dr).astype(np.int64)
        keep = (pbin >= 0) & (pbin < nr)
        idx = b[keep] * nr + pbin[keep]
        re = np.bincount(idx, weights=amp[keep] * np.cos(ph[keep]), minlength=nb * nr)
        im = np.bincount(idx, weights=amp[keep] * np.sin(ph[keep]), minlength=nb * nr)
        power = np.repeat(P / S, S)[keep]
        e_tot = np.bincount(idx, weights=power, minlength=nb * nr)
        e_obj = np.bincount(idx, weights=power * np.repeat(is_obj, S)[keep], minlength=nb * nr)
        e_phi = np.bincount(idx, weights=power * np.repeat(phi, S)[keep], minlength=nb * nr)
        inten = (re * re + im * im).reshape(nb, nr).T
        inten = self._blur(inten) * self.tvg[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(e_tot > 0, e_obj / e_tot, 0.0).reshape(nb, nr).T
            elev = np.where(e_tot > 0, e_phi / e_tot, np.nan).reshape(nb, nr).T
        return CleanPing(inten.astype(np.float32), frac.astype(np.float32), elev.astype(np.float32))

    def finish(self, ping: CleanPing, rng: np.random.Generator) -> np.ndarray:
        """Texture, noise, near-field ring-down, gain/gamma -> uint8 polar image (spec 4.4)."""
        sc = self.cfg.sonar
        nz = sc.noise
        inten = ping.intensity.astype(np.float32)
        obj = ping.object_fraction > 0.5
        tex = rng.standard_gamma(nz.k_nu_floor, size=inten.shape, dtype=np.float32)
        tex /= nz.k_nu_floor
        if obj.any():
            tex[obj] = rng.standard_gamma(nz.k_nu_object, size=int(obj.sum()), dtype=np.float32)
            tex[obj] /= nz.k_nu_object
        inten = inten * tex
        if nz.mult_sigma > 0:
            m = 1 + nz.mult_sigma * rng.standard_normal(inten.shape, dtype=np.float32)
            inten = inten * np.clip(m, 0, None)
        floor_I = self.I_ref * (sc.floor_level_at_1m / 255.0) ** (1 / sc.gamma)
        # Rayleigh electronic noise: constant before TVG, so it rises with range after it
        r = self.geometry.ranges()
        noise = (nz.add_sigma**2) * floor_I / self.tvg[r.searchsorted(1.0)]
        expo = rng.standard_exponential(inten.shape, dtype=np.float32)
        inten = inten + (noise * self.tvg[:, None]).astype(np.float32) * expo
        near = int(r.searchsorted(0.15))
        if near > 0 and sc.nearfield_amp > 0:
            jitter = 1 + 0.05 * rng.standard_normal(sc.n_beams)
            rn = r[:near, None]
            nf = (
                sc.nearfield_amp
                * self.I_ref
                * np.exp(-np.clip(rn - sc.nearfield_r0, 0, None) / sc.nearfield_decay_m)
            )
            nf = nf * (self.nf_gain * jitter)[None, :]
            inten[:near] += (nf * rng.standard_exponential((near, sc.n_beams))).astype(np.float32)
        y = 255.0 * np.clip((sc.gain / 10.0) * inten / self.I_ref, 0, None) ** sc.gamma
        return np.clip(np.round(y), 0, 255).astype(np.uint8)

    def render(self, T_WS: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One 8-bit polar ping (n_ranges, n_beams)."""
        return self.finish(self.clean(T_WS), rng)


def polar_to_fan(polar: np.ndarray, geometry: SonarGeometry) -> np.ndarray:
    """Oculus-style cartesian fan image (row 0 = far edge, +y to the right) of a polar image,
    by bilinear ``cv2.remap`` (used for contact sheets when the acoustic geometry module is
    absent)."""
    import cv2

    mx, my = _fan_maps(geometry)
    return cv2.remap(np.asarray(polar), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _fan_maps(geometry: SonarGeometry) -> tuple[np.ndarray, np.ndarray]:
    """float32 (beam, bin) source maps of the cartesian fan: the acoustic module's when present
    (one convention for the whole project), else computed here; memoised per geometry."""
    return _fan_maps_cached(
        geometry.min_range,
        geometry.max_range,
        geometry.n_beams,
        geometry.n_ranges,
        geometry.azimuth_fov,
        geometry.cartesian_width,
    )


@functools.lru_cache(maxsize=8)
def _fan_maps_cached(min_range, max_range, n_beams, n_ranges, fov, cart_width):
    geometry = SonarGeometry(
        min_range=min_range,
        max_range=max_range,
        n_beams=n_beams,
        n_ranges=n_ranges,
        azimuth_fov=fov,
        cartesian_width=cart_width,
    )
    try:
        from sonar_mast3r.acoustic.geometry import polar_to_cartesian_maps

        bx, by = polar_to_cartesian_maps(geometry)
        mx, my = np.asarray(bx, np.float32), np.asarray(by, np.float32)
    except ImportError:
        H, W = geometry.cartesian_shape()
        rr = geometry.range_resolution
        j, i = np.meshgrid(np.arange(W), np.arange(H))
        x, y = (j - (W - 1) / 2) * rr, (H - i) * rr
        rng_, az = np.hypot(x, y), np.arctan2(x, y)
        beams = geometry.beam_angles()
        mx = np.interp(az, beams, np.arange(len(beams))).astype(np.float32)
        my = (rng_ / rr - 0.5).astype(np.float32)
    inside = _fan_inside(geometry)
    mx = np.where(inside, mx, -10).astype(np.float32)
    my = np.where(inside, my, -10).astype(np.float32)
    return mx, my


def _fan_inside(geometry: SonarGeometry) -> np.ndarray:
    H, W = geometry.cartesian_shape()
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    x, y = j - (W - 1) / 2, H - i
    return (np.abs(np.arctan2(x, y)) <= geometry.azimuth_fov / 2) & (np.hypot(x, y) <= H)
