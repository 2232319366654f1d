"""Fisheye camera renderer: per-pixel rays, G-buffer, turbid-water shading and the sensor
(spec sections 2.1, 2.4 and 3).

Rendering is split so a turbidity sweep casts each frame once: :meth:`CameraRenderer.gbuffer`
(geometry, textures; turbidity-independent) then :meth:`CameraRenderer.shade` per NTU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from sonar_mast3r.io.camera import FisheyeCamera
from sonar_mast3r.sim.config import SimConfig
from sonar_mast3r.sim.optics import (
    BackscatterLUT,
    WaterIOP,
    ambient_kd,
    backscatter_lut,
    forward_scatter,
    lamp_irradiance,
    water_iop,
)
from sonar_mast3r.sim.raycast import RayCaster
from sonar_mast3r.sim.scene import MATERIAL_NAMES, SURFACE_ID, Scene

#: Kannala-Brandt coefficients and focal length at 1600x1200 of the spec's presets (sec. 3.1).
FISHEYE_PRESETS: dict[str, tuple[tuple[float, float, float, float], float]] = {
    "fisheye140": ((-0.03, 0.002, 0.0, 0.0), 852.9),
    "fisheye150": ((-0.03, 0.002, 0.0, 0.0), 800.4),
    "equidistant140": ((0.0, 0.0, 0.0, 0.0), 818.5),
    "equisolid140": ((-1 / 24, 1 / 1920, -1 / 322560, 0.0), 871.7),
}


def make_camera(cfg: SimConfig) -> FisheyeCamera:
    """The configured fisheye at its native size, scaled to the render resolution."""
    k, f = FISHEYE_PRESETS[cfg.camera.preset]
    W, H = cfg.camera.native_width, cfg.camera.native_height
    native = FisheyeCamera(W, H, f * W / 1600, f * W / 1600, (W - 1) / 2, (H - 1) / 2, k)
    return native.scaled(cfg.camera.width, cfg.camera.height)


@dataclass(eq=False)
class GBuffer:
    """Turbidity-independent result of casting one frame; all (H, W[, 3]) arrays."""

    depth: np.ndarray
    """Ray length float32, ``inf`` where nothing was hit."""
    instance: np.ndarray
    """uint8 instance id (0 floor, 1 wall, 2.. objects, 255 water surface / miss)."""
    normal_cam: np.ndarray
    """Unit normals (float32) in the camera frame, facing the camera."""
    albedo: np.ndarray
    """Linear RGB albedo, float32."""
    points_cam: np.ndarray
    """Hit points in the camera frame, float32."""
    ambient: np.ndarray
    """Relative ambient irradiance factor at the hit (cosine to the vertical, depth), float32."""

    def gt_depth(self) -> np.ndarray:
        """Ground-truth ray-length depth: NaN where the ray meets no solid surface."""
        d = self.depth.copy()
        d[~np.isfinite(d) | (self.instance == SURFACE_ID)] = np.nan
        return d


@dataclass(eq=False)
class Medium:
    """Optical state of the water for one turbidity level."""

    iop: WaterIOP
    lut: BackscatterLUT
    kd: np.ndarray


class AutoExposure:
    """Exposure product ``X = t_exp * gain`` (ms) updated towards the target mean (spec 2.4)."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg.camera.exposure
        self.X: float | None = None

    def step(self, mean_rate_g: float, full_well: float) -> tuple[float, float]:
        c = self.cfg
        X_star = c.target * full_well / max(mean_rate_g, 1e-12)
        X = X_star if self.X is None else self.X * (X_star / self.X) ** c.adapt
        X = float(np.clip(X, c.t_min_ms, c.t_max_ms * c.gain_max))
        self.X = X
        t = min(X, c.t_max_ms)
        return t, X / t


def _bilinear_wrap(tile: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup (N, 3) in a periodic tile at texel coordinates (N,)."""
    n_v, n_u = tile.shape[:2]
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu = (u - u0)[:, None].astype(np.float32)
    fv = (v - v0)[:, None].astype(np.float32)
    iu0 = u0.astype(np.int64) % n_u
    iv0 = v0.astype(np.int64) % n_v
    iu1 = (iu0 + 1) % n_u
    iv1 = (iv0 + 1) % n_v
    return (
        tile[iv0, iu0] * (1 - fu) * (1 - fv)
        + tile[iv0, iu1] * fu * (1 - fv)
        + tile[iv1, iu0] * (1 - fu) * fv
        + tile[iv1, iu1] * fu * fv
    )


def triplanar_albedo(
    scene: Scene, material: np.ndarray, points: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Albedo (N, 3) from per-material tiles projected along each hit's dominant normal axis
    (box mapping, no UVs; spec 5.2 asks for triplanar: one plane per hit is 3x cheaper)."""
    from sonar_mast3r.sim.scene import MATERIALS

    out = np.zeros((len(points), 3), np.float32)
    axis = np.argmax(np.abs(normals), 1)
    # in-plane coordinates for each projection axis: x -> (y, z), y -> (x, z), z -> (x, y)
    ia = np.where(axis == 0, 1, 0)
    ib = np.where(axis == 2, 1, 2)
    rows = np.arange(len(points))
    pa, pb = points[rows, ia], points[rows, ib]
    for mi in np.unique(material):  # a dozen materials, not pixels
        if mi < 0:
            continue
        sel = np.nonzero(material == mi)[0]
        name = MATERIAL_NAMES[mi]
        texel = MATERIALS[name]["texel"]
        # offset per projection axis so the three planes do not show the same pattern
        shift = axis[sel] * 0.377
        out[sel] = _bilinear_wrap(
            scene.textures[name], pa[sel] / texel + shift * 1000, pb[sel] / texel
        )
    return out


class CameraRenderer:
    """Renders camera frames of a scene (see module docstring)."""

    def __init__(
        self,
        scene: Scene,
        caster: RayCaster,
        cfg: SimConfig,
        camera: FisheyeCamera | None = None,
    ) -> None:
        self.scene = scene
        self.caster = caster
        self.cfg = cfg
        self.camera = camera if camera is not None else make_camera(cfg)
        rays = self.camera.rays(dtype=torch.float64)
        self.rays = rays.numpy().astype(np.float32)  # (H, W, 3)
        self.cos_axis = np.clip(self.rays[..., 2], 0.0, 1.0)
        self._media: dict[float, Medium] = {}
        clear = water_iop(0.5, cfg.water, cfg.optics)
        card = np.array([[0.0, 0.0, 0.5]], dtype=np.float32)
        e_card = lamp_irradiance(card, None, clear, cfg.lamp)[0]
        #: radiance of a rho=0.3 card at 0.5 m in clear water (green): the sensor reference
        self.L_ref = float(0.3 / math.pi * e_card[1] * math.exp(-clear.c[1] * 0.5))
        self.E_ref = e_card * np.exp(-clear.c * 0.0)
        # the seed as 32 bits, like scene.stream (a negative seed is valid there)
        self.prnu = 1.0 + cfg.camera.sensor.prnu * np.random.default_rng(
            [int(cfg.seed) & 0xFFFFFFFF, 7919]
        ).standard_normal(self.rays.shape[:2]).astype(np.float32)

    # ------------------------------------------------------------------ geometry

    def gbuffer(self, T_WC: np.ndarray) -> GBuffer:
        """Cast the frame's pixel rays from camera pose ``T_WC`` (4, 4)."""
        H, W = self.rays.shape[:2]
        R = T_WC[:3, :3].astype(np.float32)
        o = T_WC[:3, 3].astype(np.float32)
        d = self.rays.reshape(-1, 3) @ R.T
        hits = self.caster.cast(o, d)
        ok = hits.hit
        t = hits.t
        inst = np.full(H * W, SURFACE_ID, np.uint8)
        mat = np.full(H * W, -1, np.int32)
        inst[ok] = self.scene.mesh_instance[hits.geom[ok]].astype(np.uint8)
        mat[ok] = self.scene.mesh_material[hits.geom[ok]]
        n_w = self.caster.normals(hits)
        flip = np.sign(np.einsum("ij,ij->i", n_w, d))
        n_w = n_w * np.where(flip > 0, -1.0, 1.0).astype(np.float32)[:, None]
        tt = np.where(ok, t, 0.0).astype(np.float32)
        X = o + d * tt[:, None]
        albedo = np.zeros((H * W, 3), np.float32)
        albedo[ok] = triplanar_albedo(self.scene, mat[ok], X[ok], n_w[ok])
        depth_below = np.clip(self.scene.water_depth - X[:, 2], 0.0, None)
        amb = (np.clip(n_w[:, 2], 0.0, 1.0) * 0.8 + 0.2) * ok
        return GBuffer(
            depth=np.where(ok, t, np.inf).astype(np.float32).reshape(H, W),
            instance=inst.reshape(H, W),
            normal_cam=(n_w @ R).reshape(H, W, 3),
            albedo=albedo.reshape(H, W, 3),
            points_cam=(self.rays.reshape(-1, 3) * tt[:, None]).reshape(H, W, 3),
            ambient=np.stack([amb, depth_below], -1).astype(np.float32).reshape(H, W, 2),
        )

    # ------------------------------------------------------------------ optics

    def medium(self, ntu: float) -> Medium:
        """Water state at ``ntu`` (backscatter LUT built once per level and cached)."""
        key = round(float(ntu), 6)
        if key not in self._media:
            iop = water_iop(key, self.cfg.water, self.cfg.optics)
            lut = backscatter_lut(self.camera, iop, self.cfg.lamp, self.cfg.optics)
            self._media[key] = Medium(iop, lut, ambient_kd(iop, self.cfg.ambient))
        return self._media[key]

    def radiance(self, gb: GBuffer, medium: Medium) -> np.ndarray:
        """Linear scene radiance at the lens (H, W, 3), vignetted (spec 2.1, 2.4)."""
        iop = medium.iop
        E = lamp_irradiance(gb.points_cam, gb.normal_cam, iop, self.cfg.lamp)
        amb_level = self.cfg.ambient.level * self.E_ref[None, None, :]
        E_amb = amb_level * gb.ambient[..., :1] * np.exp(-medium.kd * gb.ambient[..., 1:2])
        J = gb.albedo / math.pi * (E + E_amb)
        z = np.where(np.isfinite(gb.depth), gb.depth, 10.0).astype(np.float32)
        att = np.exp(-iop.c[None, None, :] * z[..., None])
        D = J * att
        Fs = forward_scatter(J.astype(np.float32), z, iop, self.cfg.optics, self.camera.fx)
        B = medium.lut.sample(z)
        # ambient veil seen from the camera's depth (taken at the mean hit depth)
        amb_cam = amb_level * np.exp(-medium.kd * float(np.median(gb.ambient[..., 1])))
        A = (iop.b / iop.c) * amb_cam / math.pi * (1 - att)
        L = D + Fs + B + A
        return (L * (self.cos_axis**self.cfg.camera.vignetting_exp)[..., None]).astype(np.float32)

    def sensor(
        self, L: np.ndarray, ae: AutoExposure, rng: np.random.Generator
    ) -> tuple[np.ndarray, dict]:
        """Photons -> 8-bit RGB: exposure, shot/read noise, PRNU, ADC, AWB, gamma, JPEG."""
        import cv2

        s = self.cfg.camera.sensor
        rate = L / self.L_ref * s.ref_electrons / 10.0  # electrons per ms
        t_ms, gain = ae.step(float(rate[..., 1].mean()), s.full_well)
        e = rate * t_ms * self.prnu[..., None]
        e = e + np.sqrt(np.clip(e, 0, None)) * rng.standard_normal(e.shape, dtype=np.float32)
        e = e + s.read_noise * rng.standard_normal(e.shape, dtype=np.float32)
        e = np.clip(e, 0.0, s.full_well)
        levels = 2**s.adc_bits - 1
        dn = np.round(np.clip(e * gain / s.full_well, 0, 1) * levels) / levels
        means = dn.reshape(-1, 3).mean(0) + 1e-9
        awb = np.clip(means[1] / means, 1 - s.awb_clamp, 1 + s.awb_clamp)
        dn = np.clip(dn * awb, 0, 1)
        if self.cfg.camera.gamma_srgb:
            dn = np.where(dn <= 0.0031308, 12.92 * dn, 1.055 * np.power(dn, 1 / 2.4) - 0.055)
        img = np.round(dn * 255).astype(np.uint8)
        if s.jpeg_quality > 0:
            _ok, buf = cv2.imencode(
                ".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(s.jpeg_quality)]
            )
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
        return img, {"exposure_ms": t_ms, "gain": gain}

    def shade(
        self, gb: GBuffer, ntu: float, ae: AutoExposure, rng: np.random.Generator
    ) -> tuple[np.ndarray, dict]:
        """8-bit RGB image (H, W, 3) of a G-buffer at turbidity ``ntu``."""
        return self.sensor(self.radiance(gb, self.medium(ntu)), ae, rng)
