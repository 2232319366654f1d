"""TEST DOUBLES (never shipped in ``src/``): an analytic scene and a ground-truth pointmap backend.

* :func:`cast_scene` ray-casts a tiny analytic scene (floor plane z = 0 plus spheres) exactly.
* :func:`synthetic_dataset` builds a :class:`Dataset` with a camera pass over that scene:
  textured images, measured (noisy) arm poses in ``frame.pose``, the true poses in
  ``dataset.ground_truth.camera_poses`` and exact ray-length depth in ``frame.depth``.
* :class:`GroundTruthPointmapDouble` is a :class:`PointmapModel` test double returning
  ground-truth pointmaps at a random unknown scale per pair plus noise; its confidences come from
  the image contrast (a hazy frame gets low confidence, like MASt3R), its descriptors are a fixed
  random function of the true world point.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

from sonar_mast3r.io import (
    CameraFrame,
    Dataset,
    FisheyeCamera,
    GroundTruth,
    OccupancyGrid,
    OpticalPass,
    PinholeCamera,
)
from sonar_mast3r.models.base import EncodedImage, PairPrediction, PointmapModel


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float


DEFAULT_SPHERES = (
    Sphere((0.05, 0.0, 0.03), 0.08),
    Sphere((-0.15, 0.1, 0.0), 0.06),
    Sphere((0.2, -0.1, 0.0), 0.07),
    Sphere((0.4, 0.08, 0.02), 0.09),
)


def cast_scene(origin: torch.Tensor, dirs: torch.Tensor, spheres=DEFAULT_SPHERES) -> torch.Tensor:
    """Ray lengths (...,) of unit rays ``dirs`` (..., 3) from ``origin`` (3,); NaN = no hit."""
    o = origin.to(dirs.dtype)
    t_best = torch.full(dirs.shape[:-1], float("inf"), dtype=dirs.dtype)
    t_floor = -o[2] / dirs[..., 2]
    t_best = torch.where((t_floor > 0) & (dirs[..., 2] < 0), t_floor, t_best)
    for s in spheres:
        c = torch.tensor(s.center, dtype=dirs.dtype)
        oc = o - c
        b = (dirs * oc).sum(-1)
        disc = b * b - (oc @ oc - s.radius**2)
        t = -b - torch.sqrt(disc.clamp_min(0))
        hit = (disc > 0) & (t > 0)
        t_best = torch.where(hit & (t < t_best), t, t_best)
    return torch.where(torch.isfinite(t_best), t_best, torch.full_like(t_best, float("nan")))


def texture(P: torch.Tensor, seed: int = 7) -> torch.Tensor:
    """Procedural RGB in [0, 1] of world points (..., 3): a sum of random sinusoids."""
    g = torch.Generator().manual_seed(seed)
    freqs = torch.randn(24, 3, generator=g, dtype=torch.float64) * 60.0
    phase = torch.rand(24, generator=g, dtype=torch.float64) * 2 * math.pi
    mix = torch.rand(24, 3, generator=g, dtype=torch.float64) - 0.5
    f = torch.sin(P.double() @ freqs.T + phase)  # (..., 24)
    return (0.5 + 0.25 * (f @ mix) / math.sqrt(6)).clamp(0, 1)


def look_at(position: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV camera-to-world pose at ``position`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack((x, y, z), 1)
    T[:3, 3] = position
    return T


def _perturb(T: np.ndarray, rng: np.random.Generator, pos: float, rot_deg: float) -> np.ndarray:
    w = rng.normal(0, math.radians(rot_deg), 3)
    th = np.linalg.norm(w)
    Kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    R = (
        np.eye(3)
        + (math.sin(th) / max(th, 1e-12)) * Kx
        + ((1 - math.cos(th)) / max(th, 1e-12) ** 2) * Kx @ Kx
    )
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] += rng.normal(0, pos, 3)
    return out


def synthetic_dataset(
    n_frames: int = 24,
    *,
    width: int = 160,
    height: int = 120,
    fisheye: bool = True,
    height_m: float = 0.45,
    path_length: float = 0.5,
    pose_noise_m: float = 0.003,
    pose_noise_deg: float = 0.2,
    haze_frames: tuple[int, int] | None = None,
    seed: int = 0,
) -> Dataset:
    """A camera pass over the analytic scene (see module docstring); ``haze_frames=(a, b)`` turns
    frames a..b-1 into nearly uniform haze (a turbid gap)."""
    rng = np.random.default_rng(seed)
    if fisheye:
        cam = FisheyeCamera(
            width,
            height,
            0.45 * width,
            0.45 * width,
            (width - 1) / 2,
            (height - 1) / 2,
            (-0.03, 0.002, 0.0, 0.0),
        )
    else:
        cam = PinholeCamera(
            width, height, 0.8 * width, 0.8 * width, (width - 1) / 2, (height - 1) / 2
        )
    rays = cam.rays(dtype=torch.float64)
    frames, true_poses = [], []
    for i in range(n_frames):
        a = i / max(n_frames - 1, 1)
        pos = np.array([-0.2 + path_length * a, 0.05 * math.sin(3 * a), height_m])
        target = pos + np.array([0.12, 0.0, -height_m])
        T = look_at(pos, target)
        true_poses.append(T)
        d_cam = rays
        d_world = d_cam @ torch.as_tensor(T[:3, :3]).T
        depth = cast_scene(torch.as_tensor(T[:3, 3]), d_world)
        P = torch.as_tensor(T[:3, 3]) + depth.unsqueeze(-1) * d_world
        img = texture(torch.nan_to_num(P))
        img = torch.where(torch.isfinite(depth).unsqueeze(-1), img, torch.full_like(img, 0.2))
        if haze_frames and haze_frames[0] <= i < haze_frames[1]:
            img = 0.55 + 0.02 * (img - 0.5)
        noise = torch.as_tensor(rng.normal(0, 0.01, img.shape))
        u8 = ((img + noise).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        meas = _perturb(T, rng, pose_noise_m, pose_noise_deg)
        frames.append(CameraFrame(u8, 0.1 * i, meas, i, depth.float().numpy()))
    return Dataset(
        root=Path("."),
        name="synthetic-double",
        optical=OpticalPass(cam, frames),
        ground_truth=GroundTruth(camera_poses=np.stack(true_poses)),
    )


def image_key(img_u8: np.ndarray | torch.Tensor) -> str:
    """Content key of a preprocessed uint8 image (how the double recognises a frame)."""
    a = np.ascontiguousarray(torch.as_tensor(img_u8).cpu().numpy().astype(np.uint8))
    return hashlib.sha1(a.tobytes()).hexdigest()


def world_descriptors(P: torch.Tensor, dim: int = 24, seed: int = 3) -> torch.Tensor:
    """Unit descriptors (..., dim): random Fourier features of world points (..., 3)."""
    g = torch.Generator().manual_seed(seed)
    Wf = torch.randn(dim, 3, generator=g, dtype=torch.float32) * 25.0
    b = torch.rand(dim, generator=g) * 2 * math.pi
    d = torch.cos(P.float() @ Wf.T + b)
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def contrast_confidence(img: torch.Tensor, gain: float = 12.0, ref: float = 0.05) -> torch.Tensor:
    """(B, 3, H, W) images in [-1, 1] -> (B, H, W) confidence ``1 + gain·tanh(contrast/ref)``.

    The contrast is the local mean gradient of the 5x5-smoothed gray image, so pixel noise on a
    hazy frame does not count as texture.
    """
    gray = (img.mean(1, keepdim=True) + 1) / 2
    gray = F.avg_pool2d(gray, 5, stride=1, padding=2, count_include_pad=False)
    gx = gray[..., :, 1:] - gray[..., :, :-1]
    gy = gray[..., 1:, :] - gray[..., :-1, :]
    g = F.pad(gx.abs(), (0, 1)) + F.pad(gy.abs(), (0, 0, 0, 1))
    g = F.avg_pool2d(g, 7, stride=1, padding=3, count_include_pad=False)
    return 1 + gain * torch.tanh(g[:, 0] / ref)


class GroundTruthPointmapDouble(PointmapModel):
    """TEST DOUBLE backend: exact pointmaps from registered ground truth, random scale per pair.

    Register every preprocessed image with :meth:`register` (its true pose and its ray-length depth
    on the preprocessed pinhole grid). ``predict`` then returns ``λ`` times the true pointmaps
    (``λ`` log-uniform in ``scale_range``, drawn per pair) with multiplicative depth noise.
    """

    name = "test-double-gt"

    def __init__(
        self,
        camera: PinholeCamera,
        *,
        scale_range: tuple[float, float] = (0.3, 3.0),
        noise: float = 0.005,
        needs_pose: bool = False,
        seed: int = 0,
        device: str = "cpu",
    ) -> None:
        super().__init__(device)
        self.camera = camera
        self.scale_range = scale_range
        self.noise = noise
        self.needs_pose = needs_pose
        self.gen = torch.Generator().manual_seed(seed)
        self.truth: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self.rays = camera.rays(dtype=torch.float64)
        self.scales_drawn: list[float] = []

    def register(self, img_u8: np.ndarray, T_WC: np.ndarray, depth: np.ndarray) -> None:
        self.truth[image_key(img_u8)] = (torch.as_tensor(T_WC), torch.as_tensor(depth).double())

    def encode(self, img: torch.Tensor) -> EncodedImage:
        u8 = ((img.detach().cpu() * 0.5 + 0.5) * 255).round().clamp(0, 255).to(torch.uint8)
        keys = [image_key(u8[b].permute(1, 2, 0)) for b in range(img.shape[0])]
        missing = [k for k in keys if k not in self.truth]
        if missing:
            raise KeyError("test double: image not registered")
        return EncodedImage(image=img, features=keys)

    def _points(self, key: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        T, depth = self.truth[key]
        ok = torch.isfinite(depth)
        d = torch.where(ok, depth, torch.nanmedian(depth) if ok.any() else torch.ones_like(depth))
        X = d.unsqueeze(-1) * self.rays
        return T, X, ok

    def predict_encoded(self, enc_i, enc_j, T_ij=None, K=None) -> PairPrediction:
        out = {k: [] for k in ("X_ii", "X_ji", "C_i", "C_j", "D_i", "D_j", "Q_i", "Q_j")}
        Ci_all = contrast_confidence(enc_i.image.float().cpu())
        Cj_all = contrast_confidence(enc_j.image.float().cpu())
        for b, (ki, kj) in enumerate(zip(enc_i.features, enc_j.features, strict=True)):
            lo, hi = math.log(self.scale_range[0]), math.log(self.scale_range[1])
            lam = math.exp(lo + (hi - lo) * float(torch.rand(1, generator=self.gen)))
            self.scales_drawn.append(lam)
            Ti, Xi, oki = self._points(ki)
            Tj, Xj, okj = self._points(kj)
            Tij = torch.linalg.inv(Ti) @ Tj
            Xji = Xj @ Tij[:3, :3].T + Tij[:3, 3]
            Pi = Xi @ Ti[:3, :3].T + Ti[:3, 3]
            Pj = Xj @ Tj[:3, :3].T + Tj[:3, 3]
            ni = 1 + self.noise * torch.randn(
                Xi.shape[:-1], generator=self.gen, dtype=torch.float64
            )
            nj = 1 + self.noise * torch.randn(
                Xj.shape[:-1], generator=self.gen, dtype=torch.float64
            )
            Ci = torch.where(oki, Ci_all[b].double(), torch.ones_like(ni))
            Cj = torch.where(okj, Cj_all[b].double(), torch.ones_like(nj))
            out["X_ii"].append(lam * Xi * ni.unsqueeze(-1))
            out["X_ji"].append(lam * Xji * nj.unsqueeze(-1))
            out["C_i"].append(Ci)
            out["C_j"].append(Cj)
            out["D_i"].append(world_descriptors(Pi))
            out["D_j"].append(world_descriptors(Pj))
            out["Q_i"].append(Ci - 1)
            out["Q_j"].append(Cj - 1)
        dev = enc_i.image.device
        return PairPrediction(**{k: torch.stack(v).float().to(dev) for k, v in out.items()})


class AnalyticDepthDouble:
    """TEST DOUBLE of ``F_D``: exact ray-length depth of the analytic scene, optionally biased.

    ``bias`` shortens every depth by that many metres (a coarse voxel grid renders surfaces
    early); ``outliers`` replaces that fraction of pixels with random depths.
    """

    def __init__(
        self, spheres=DEFAULT_SPHERES, bias: float = 0.0, outliers: float = 0.0, seed: int = 0
    ) -> None:
        self.spheres = spheres
        self.bias = bias
        self.outliers = outliers
        self.gen = torch.Generator().manual_seed(seed)

    def __call__(self, camera: PinholeCamera, T_WC: np.ndarray) -> torch.Tensor:
        rays = camera.rays(dtype=torch.float64)
        T = torch.as_tensor(T_WC)
        d = cast_scene(T[:3, 3], rays @ T[:3, :3].T, self.spheres) - self.bias
        if self.outliers > 0:
            m = torch.rand(d.shape, generator=self.gen) < self.outliers
            d = torch.where(m, 0.1 + torch.rand(d.shape, generator=self.gen, dtype=d.dtype), d)
        return d.float()


def register_dataset(model: GroundTruthPointmapDouble, dataset: Dataset, rectifier) -> None:
    """Register every frame's rectified image, TRUE pose and rectified GT depth with the double."""
    true = dataset.ground_truth.camera_poses
    for k, f in enumerate(dataset.optical.frames):
        rf = rectifier(f.image, f.depth)
        model.register(rf.image, true[k], rf.depth)


def analytic_grid(voxel: float = 0.01, spheres=DEFAULT_SPHERES) -> OccupancyGrid:
    """Occupancy grid of the analytic scene: voxels whose centre is inside a sphere or under the
    floor (z < 0), over x in [-0.45, 1.75], y in [-0.45, 0.45], z in [-0.04, 0.2] metres."""
    origin = np.array([-0.45, -0.45, -0.04])
    shape = np.ceil((np.array([1.75, 0.45, 0.2]) - origin) / voxel).astype(int)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    c = origin + (idx + 0.5) * voxel
    occ = c[..., 2] < 0
    for s in spheres:
        occ |= np.linalg.norm(c - np.array(s.center), axis=-1) < s.radius
    return OccupancyGrid(occ, origin, voxel)
