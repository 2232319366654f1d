"""The tank scene: floor heightfield, wall, water surface and the paper's ten objects
(spec section 5), with procedural albedo textures for dense matching (section 5.2).

World frame: origin at the centre of the tank floor (nominal sediment surface), z up.
Objects are watertight meshes built from primitives with manifold CSG (``trimesh`` +
``manifold3d``); each records the dimension its paper size refers to (``docs/decisions.md``).
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass, field

import numpy as np
import trimesh

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.io.dataset import FloorHeightfield
from sonar_mast3r.sim.config import SceneConfig

#: Paper sizes (Table II) in metres.
OBJECT_SIZES: dict[str, float] = {
    "cargo_net": 0.363,
    "push_core": 0.325,
    "brick": 0.202,
    "shackle": 0.134,
    "milk_crate": 0.328,
    "cinder_block": 0.395,
    "mug": 0.118,
    "pipe": 0.097,
    "stick": 0.038,
    "rock": 0.479,
}

#: Default layout (spec section 5.4): x, y [m], yaw [deg].
DEFAULT_LAYOUT: dict[str, tuple[float, float, float]] = {
    "cinder_block": (0.45, 0.35, 20.0),
    "milk_crate": (-0.05, 0.45, -10.0),
    "cargo_net": (0.35, 0.00, 10.0),
    "rock": (0.50, -0.40, 35.0),
    "push_core": (-0.05, -0.50, 0.0),
    "brick": (0.00, 0.05, 105.0),
    "shackle": (0.05, -0.20, 105.0),
    "mug": (-0.10, -0.30, 105.0),
    "pipe": (0.25, 0.60, 105.0),
    "stick": (-0.30, 0.50, 75.0),
}

#: Material of each object and linear-RGB base albedo (spec section 5.2), plus sonar
#: backscatter (mu in dB, specular ratio; spec section 4.3).
MATERIALS: dict[str, dict] = {
    "sediment": {"albedo": (0.30, 0.27, 0.22), "mu_db": -27.0, "spec": 0.0, "texel": 0.002},
    "wall": {"albedo": (0.55, 0.55, 0.55), "mu_db": -19.6, "spec": 30.0, "texel": 0.004},
    "water_surface": {"albedo": (0.02, 0.03, 0.04), "mu_db": -60.0, "spec": 0.0, "texel": 0.01},
    "concrete": {"albedo": (0.38, 0.37, 0.35), "mu_db": -21.6, "spec": 0.0, "texel": 0.0007},
    "hdpe": {"albedo": (0.02, 0.05, 0.16), "mu_db": -31.6, "spec": 5.0, "texel": 0.0008},
    "rope": {"albedo": (0.55, 0.45, 0.20), "mu_db": -30.8, "spec": 0.0, "texel": 0.0005},
    "rock": {"albedo": (0.33, 0.32, 0.30), "mu_db": -20.0, "spec": 0.0, "texel": 0.0008},
    "polycarbonate": {"albedo": (0.60, 0.62, 0.65), "mu_db": -28.5, "spec": 10.0, "texel": 0.0007},
    "brick": {"albedo": (0.42, 0.20, 0.13), "mu_db": -22.3, "spec": 0.0, "texel": 0.0006},
    "steel": {"albedo": (0.45, 0.45, 0.45), "mu_db": -18.9, "spec": 30.0, "texel": 0.0005},
    "ceramic": {"albedo": (0.80, 0.78, 0.72), "mu_db": -20.1, "spec": 20.0, "texel": 0.0006},
    "pvc": {"albedo": (0.85, 0.85, 0.85), "mu_db": -26.7, "spec": 10.0, "texel": 0.0007},
    "wood": {"albedo": (0.35, 0.25, 0.15), "mu_db": -34.8, "spec": 0.0, "texel": 0.0005},
}
MATERIAL_NAMES: tuple[str, ...] = tuple(MATERIALS)

OBJECT_MATERIAL: dict[str, str] = {
    "cargo_net": "rope",
    "push_core": "polycarbonate",
    "brick": "brick",
    "shackle": "steel",
    "milk_crate": "hdpe",
    "cinder_block": "concrete",
    "mug": "ceramic",
    "pipe": "pvc",
    "stick": "wood",
    "rock": "rock",
}

#: Instance ids (spec section 7.2): 0 floor, 1 wall, 2.. objects; the water surface is 255.
FLOOR_ID, WALL_ID, SURFACE_ID = 0, 1, 255


def stream(seed: int, name: str, *extra: int) -> np.random.Generator:
    """Deterministic random stream named ``name`` derived from the dataset seed (spec sec. 1)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode()), *extra])


@dataclass(eq=False)
class SceneObject:
    """One placed object: world-frame mesh and its ground-truth box and size."""

    name: str
    mesh: trimesh.Trimesh
    material: str
    instance_id: int
    size: float
    size_definition: str
    center: np.ndarray
    rotation: np.ndarray
    extents: np.ndarray
    size_axis: int | None = None


@dataclass(eq=False)
class Scene:
    """Meshes and materials of the tank. Geometry index i of :attr:`meshes` has
    material :attr:`mesh_material` [i] and instance id :attr:`mesh_instance` [i]."""

    meshes: list[trimesh.Trimesh]
    mesh_material: np.ndarray
    mesh_instance: np.ndarray
    objects: list[SceneObject]
    floor: FloorHeightfield | None
    textures: dict[str, np.ndarray] = field(default_factory=dict)
    """Material name -> (T, T, 3) float32 linear albedo tile."""
    tank_radius: float = 1.05
    water_depth: float = 1.5

    def scene_mesh(self) -> trimesh.Trimesh:
        """Everything but the water surface, concatenated (world frame)."""
        keep = [m for m, i in zip(self.meshes, self.mesh_instance, strict=True) if i != SURFACE_ID]
        return trimesh.util.concatenate(keep)


# --------------------------------------------------------------------------- primitives


def _box(ext, center=(0, 0, 0)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=ext).apply_translation(center)


def _cyl(r, h, center=(0, 0, 0), axis="z", sections=32) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections)
    if axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (0, 1, 0)))
    elif axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1, 0, 0)))
    return m.apply_translation(center)


def _union(parts):
    return trimesh.boolean.union(parts, engine="manifold")


def _diff(a, cutters):
    return trimesh.boolean.difference([a, *cutters], engine="manifold")


def _cinder_block() -> trimesh.Trimesh:
    web = (0.395 - 2 * 0.150) / 3
    cx = 0.075 + web / 2
    cores = [_box((0.150, 0.130, 0.3), (s * cx, 0, 0.097)) for s in (-1, 1)]
    return _diff(_box((0.395, 0.194, 0.194), (0, 0, 0.097)), cores)


def _brick() -> trimesh.Trimesh:
    holes = [_cyl(0.014, 0.1, (x, 0, 0.0285)) for x in (-0.06, 0.0, 0.06)]
    return _diff(_box((0.202, 0.095, 0.057), (0, 0, 0.0285)), holes)


def _milk_crate() -> trimesh.Trimesh:
    w, h, t = 0.328, 0.279, 0.008
    shell = _box((w, w, h), (0, 0, h / 2))
    inner = _box((w - 2 * t, w - 2 * t, h), (0, 0, h / 2 + 0.006))
    cut_x, cut_y, cut_b = [], [], []
    for zc in np.arange(0.035, h - 0.03, 0.022):
        for c in np.arange(-0.135, 0.136, 0.030):
            cut_x.append(_box((0.022, 0.5, 0.013), (c, 0, zc)))
            cut_y.append(_box((0.5, 0.022, 0.013), (0, c, zc)))
    for c in np.arange(-0.13, 0.131, 0.026):  # base grid
        for d in np.arange(-0.13, 0.131, 0.026):
            cut_b.append(_box((0.018, 0.018, 0.03), (c, d, 0.0)))
    # disjoint boxes concatenated are one valid manifold cutter each: three booleans, not 500
    cutters = [trimesh.util.concatenate(c) for c in (cut_x, cut_y, cut_b)]
    cutters.append(_box((0.11, 0.5, 0.03), (0, 0, h - 0.045)))  # handle slots
    return _diff(_diff(shell, [inner]), cutters)


def _mug() -> trimesh.Trimesh:
    body = _cyl(0.041, 0.095, (0, 0, 0.0475), sections=48)
    handle = trimesh.creation.torus(0.030, 0.006, major_sections=48, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1, 0, 0)))
    handle.apply_translation((0.041, 0, 0.0475))
    cavity = _cyl(0.036, 0.1, (0, 0, 0.008 + 0.05), sections=48)
    return _diff(_union([body, handle]), [cavity])


def _pipe(as_diameter: bool) -> trimesh.Trimesh:
    od, L = (0.097, 0.300) if as_diameter else (0.0334, 0.097)
    idm = od * 26.6 / 33.4
    outer = _cyl(od / 2, L, (0, 0, od / 2), axis="x", sections=48)
    return _diff(outer, [_cyl(idm / 2, L + 0.02, (0, 0, od / 2), axis="x", sections=48)])


def _push_core() -> trimesh.Trimesh:
    r = 0.035
    tube = _cyl(r, 0.300, (0, 0, r), axis="x", sections=48)
    bore = _cyl(0.032, 0.300, (-0.005, 0, r), axis="x", sections=48)
    stem = _cyl(0.006, 0.02, (0.160, 0, r), axis="x", sections=16)
    bar = _cyl(0.006, 0.065, (0.169, 0, r), axis="y", sections=16)
    return _union([_diff(tube, [bore]), stem, bar])


def _shackle() -> trimesh.Trimesh:
    R, r = 0.0255, 0.008
    torus = trimesh.creation.torus(R, r, major_sections=48, minor_sections=16)
    bow = _diff(torus, [_box((0.1, 0.2, 0.1), (0.05, 0, 0))])
    legs = [_cyl(r, 0.082, (0.041, s * R, 0), axis="x", sections=16) for s in (-1, 1)]
    eyes = []
    for s in (-1, 1):
        e = trimesh.creation.torus(0.012, 0.006, major_sections=32, minor_sections=12)
        e.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1, 0, 0)))
        eyes.append(e.apply_translation((0.082 + 0.008, s * R, 0)))
    pin = _cyl(0.0095, 0.067, (0.090, 0, 0), axis="y", sections=24)
    head = _cyl(0.014, 0.008, (0.090, 0.037, 0), axis="y", sections=24)
    m = _union([bow, *legs, *eyes, pin, head])
    return m.apply_translation((0, 0, -m.bounds[0, 2]))


def _stick(as_diameter: bool, rng: np.random.Generator) -> trimesh.Trimesh:
    d, L = (0.038, 0.450) if as_diameter else (0.008, 0.038)
    m = trimesh.creation.cylinder(radius=d / 2, height=L, sections=24)
    m = m.subdivide_to_size(L / 24)
    v = m.vertices.copy()
    s = v[:, 2] / L  # -0.5..0.5 along the axis
    v[:, 1] += 0.04 * (L / 0.45) * (1 - 4 * s * s)  # slight bow (horizontal once laid)
    m = trimesh.Trimesh(v, m.faces)
    knots = [
        trimesh.creation.icosphere(2, radius=d * 0.28).apply_translation(
            (d * 0.4 * c, 0.04 * (L / 0.45) * (1 - 4 * z * z) + d * 0.4 * sn, z * L)
        )
        for z, c, sn in [
            (rng.uniform(-0.4, 0.4), *np.cos(rng.uniform(0, 6.3, 1)), *np.sin([0.7]))
            for _ in range(3)
        ]
    ]
    m = _union([m, *knots])
    m.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (0, 1, 0)))
    return m.apply_translation((0, 0, -m.bounds[0, 2]))


def _rock(rng: np.random.Generator) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(4)
    v = m.vertices
    # radial displacement by a smooth random field: sum of a few random spherical waves
    disp = np.zeros(len(v))
    for k in (2, 4, 8):
        dirs = rng.normal(size=(6, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        ph = rng.uniform(0, 2 * np.pi, 6)
        disp += np.sin(k * v @ dirs.T + ph).sum(1) / (k * 3)
    disp = 0.08 * disp / (np.abs(disp).max() + 1e-9)
    v = v * (1 + disp)[:, None] * np.array([0.24, 0.16, 0.11])
    m = trimesh.Trimesh(v, m.faces)
    return m.apply_translation((0, 0, -m.bounds[0, 2]))


def _cargo_net(rng: np.random.Generator) -> trimesh.Trimesh:
    pitch, rr = 0.035, 0.0025
    nx, ny = round(0.363 / pitch), round(0.300 / pitch)
    xs = (np.arange(nx + 1) - nx / 2) * pitch
    ys = (np.arange(ny + 1) - ny / 2) * pitch
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    bumps = rng.uniform(0.0, 0.02, size=X.shape)
    Z = 0.0045 + bumps * (np.abs(X) < 0.14) * (np.abs(Y) < 0.11)
    P = np.stack([X, Y, Z], -1)
    rk = 0.0045
    knots, ropes = [], {(1, 0): [], (0, 1): []}
    for i in range(nx + 1):
        for j in range(ny + 1):
            knots.append(trimesh.creation.icosphere(1, radius=rk).apply_translation(P[i, j]))
            for di, dj in ropes:
                if i + di <= nx and j + dj <= ny:
                    a, b = P[i, j], P[i + di, j + dj]
                    u = (b - a) / np.linalg.norm(b - a)
                    # ropes end inside the knots so same-direction ropes never touch: each
                    # group is a set of disjoint solids, three unions instead of hundreds
                    seg = np.stack([a + 0.6 * rk * u, b - 0.6 * rk * u])
                    ropes[(di, dj)].append(trimesh.creation.cylinder(rr, segment=seg, sections=8))
    parts = [trimesh.util.concatenate(g) for g in (knots, *ropes.values())]
    m = _union(parts)
    return m.apply_translation((0, 0, -m.bounds[0, 2]))


def build_object(name: str, cfg: SceneConfig, seed: int) -> tuple[trimesh.Trimesh, str, int | None]:
    """Mesh of object ``name`` in its local frame (resting on z = 0, centred in x, y),
    its size definition and the local axis of a diameter size."""
    mesh, size_def, axis = _build_object_cached(name, cfg.stick_pipe_as_diameter, seed)
    return mesh.copy(), size_def, axis


@functools.lru_cache(maxsize=64)
def _build_object_cached(name: str, diam: bool, seed: int):
    rng = stream(seed, f"object_{name}")
    builders = {
        "cargo_net": lambda: _cargo_net(rng),
        "push_core": _push_core,
        "brick": _brick,
        "shackle": _shackle,
        "milk_crate": _milk_crate,
        "cinder_block": _cinder_block,
        "mug": _mug,
        "pipe": lambda: _pipe(diam),
        "stick": lambda: _stick(diam, rng),
        "rock": lambda: _rock(rng),
    }
    if name not in builders:
        raise ConfigError(f"unknown scene object {name!r}; choose from {sorted(builders)}")
    mesh = builders[name]()
    lo, hi = mesh.bounds
    mesh.apply_translation((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]))
    size = OBJECT_SIZES[name]
    if name in ("pipe", "stick") and diam:
        return mesh, "diameter", 1
    # obb_max_extent: rescale so the largest extent is exactly the paper's size
    mesh.apply_scale(size / float(np.max(mesh.extents)))
    return mesh, "obb_max_extent", None


# --------------------------------------------------------------------------- floor, tank


def _periodic_fbm(rng: np.random.Generator, n: int, beta: float, lo_cut: float = 1.0) -> np.ndarray:
    """Periodic fractal noise (n, n), zero mean, unit std: white noise shaped by 1/f^beta."""
    import scipy.fft

    white = rng.standard_normal((n, n), dtype=np.float32)
    fy = np.fft.fftfreq(n).astype(np.float32) * n
    fx = np.fft.rfftfreq(n).astype(np.float32) * n
    fr = np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)
    amp = np.where(fr >= lo_cut, 1.0 / np.maximum(fr, 1e-9) ** beta, 0.0).astype(np.float32)
    out = scipy.fft.irfft2(scipy.fft.rfft2(white, workers=2) * amp, s=(n, n), workers=2)
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _worley(rng: np.random.Generator, n: int, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Periodic Worley cells on an (n, n) tile from a jittered grid of about ``cells`` seeds:
    (cell id, F2 - F1 edge distance in texels)."""
    g = max(2, round(math.sqrt(cells)))
    s = n / g
    jit = rng.uniform(0, 1, (g, g, 2)).astype(np.float32)
    ax = np.arange(n, dtype=np.float32) + 0.5
    cy = (ax // s).astype(np.int64)[:, None]
    cx = (ax // s).astype(np.int64)[None, :]
    v, u = ax[:, None], ax[None, :]
    d1 = np.full((n, n), np.inf, np.float32)
    d2 = np.full((n, n), np.inf, np.float32)
    ident = np.zeros((n, n), np.int64)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            jy, jx = cy + dy, cx + dx
            wy, wx = jy % g, jx % g
            jj = jit[wy, wx]  # (n, n, 2)
            d = np.hypot((jx + jj[..., 0]) * s - u, (jy + jj[..., 1]) * s - v)
            closer = d < d1
            d2 = np.where(closer, d1, np.minimum(d2, d))
            ident = np.where(closer, wy * g + wx, ident)
            d1 = np.where(closer, d, d1)
    return ident, d2 - d1


def build_floor(cfg: SceneConfig, seed: int) -> tuple[FloorHeightfield, trimesh.Trimesh]:
    """Gravel/sediment heightfield (fBm + pebbles) and its triangle mesh."""
    rng = stream(seed, "floor_height")
    half = cfg.tank_radius_m + 0.03
    n = math.ceil(2 * half / cfg.floor_cell_m) + 1
    xs = np.linspace(-half, half, n)
    base = _periodic_fbm(rng, n, beta=1.6, lo_cut=2.0) * cfg.floor_rms_m
    # pebbles: Worley cells of 5-20 mm, domed by the F2-F1 distance (3 mm relief)
    cell_px = max(2.0, 0.012 / cfg.floor_cell_m)
    _ids, edge = _worley(rng, n, max(16, int((n / cell_px) ** 2)))
    dome = np.clip(edge / (cell_px * 0.5), 0, 1) ** 0.5 * 0.003
    h = base + dome - dome.mean()
    floor = FloorHeightfield(xs, xs.copy(), h)
    X, Y = np.meshgrid(xs, xs)
    verts = np.stack([X.ravel(), Y.ravel(), h.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    return floor, trimesh.Trimesh(verts, faces, process=False)


def _wall_mesh(cfg: SceneConfig) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(
        radius=cfg.tank_radius_m, height=cfg.water_depth_m + 0.3, sections=256
    )
    m.apply_translation((0, 0, (cfg.water_depth_m + 0.3) / 2 - 0.15))
    side = np.abs(m.face_normals[:, 2]) < 0.5
    m.update_faces(side)
    m.remove_unreferenced_vertices()
    return m


def _surface_mesh(cfg: SceneConfig) -> trimesh.Trimesh:
    r = cfg.tank_radius_m + 0.1
    return _box((2 * r, 2 * r, 0.001), (0, 0, cfg.water_depth_m + 0.0005))


# --------------------------------------------------------------------------- textures


def _tile(material: str, seed: int, n: int) -> np.ndarray:
    """Linear-RGB albedo tile (n, n, 3) float32 for ``material`` (spec section 5.2 recipes)."""
    rng = stream(seed, f"texture_{material}")
    base = np.asarray(MATERIALS[material]["albedo"], np.float32)
    lo = _periodic_fbm(rng, n, 1.2, 2.0)
    hi = _periodic_fbm(rng, n, 0.6, 8.0)
    m = np.ones((n, n), np.float32)
    tint = np.zeros((n, n, 3), np.float32)
    if material == "sediment":
        # gravel: rounded pebbles (~16 mm) of varied grey-brown tones with dark gaps
        ids, edge = _worley(rng, n, (n // 8) ** 2)
        n_cells = ids.max() + 1
        cell_val = rng.lognormal(0.0, 0.45, n_cells)[ids] - 1.0
        cell_hue = rng.normal(0, 0.03, (n_cells, 3))[ids]
        dome = np.clip(edge / 4.0, 0, 1) ** 0.6
        grains = (rng.uniform(size=(n, n)) < 0.02) * rng.uniform(-0.5, 0.8, (n, n))
        m = (1 + 0.1 * lo + cell_val + 0.12 * hi + grains) * (0.15 + 0.85 * dome)
        tint = cell_hue
    elif material == "wall":
        m = 1 + 0.05 * lo + 0.02 * hi
    elif material == "water_surface":
        m = 1 + 0.1 * lo
    elif material in ("concrete", "rock"):
        spk = sum(_periodic_fbm(rng, n, 0.2, f) * w for f, w in ((4, 0.04), (16, 0.06), (64, 0.08)))
        pores = (rng.uniform(size=(n, n)) < 0.004).astype(np.float32)
        m = 1 + 0.12 * lo + spk + 0.15 * hi - 0.5 * pores
        if material == "rock":
            veins = np.exp(-np.abs(_periodic_fbm(rng, n, 1.4, 2.0)) * 12)
            m = m + 0.15 * veins
    elif material == "brick":
        m = 1 + 0.12 * lo + 0.14 * hi
        tint = 0.08 * lo[..., None] * np.array([0.2, 0.5, 0.6])
    elif material == "steel":
        rust = np.clip(_periodic_fbm(rng, n, 1.5, 2.0) - 1.0, 0, None)
        m = 1 + 0.15 * lo + 0.08 * hi - 0.4 * rust
        tint = rust[..., None] * np.array([0.25, 0.0, -0.15])
    elif material == "rope":
        v = np.arange(n)[:, None] + 0 * np.arange(n)[None, :]
        stripes = np.sin(2 * np.pi * (v + np.arange(n)[None, :]) / 8.0)
        m = 1 + 0.25 * stripes + 0.12 * hi + 0.1 * lo
    elif material == "wood":
        grain = np.sin(2 * np.pi * (np.arange(n)[None, :] / 6.0 + 1.5 * lo))
        m = 1 + 0.2 * grain + 0.15 * hi + 0.1 * lo
    else:  # hdpe, ceramic, pvc, polycarbonate: smooth moulded surfaces with print / grime
        print_band = (np.abs(_periodic_fbm(rng, n, 2.0, 1.0)) > 1.5).astype(np.float32)
        m = 1 + 0.06 * lo + 0.08 * hi - 0.35 * print_band
    albedo = base[None, None, :] * np.asarray(m, np.float32)[..., None] * (1 + tint)
    return np.clip(albedo, 0.005, 0.95).astype(np.float32)


@functools.lru_cache(maxsize=4)
def build_textures(seed: int, texture_px: int) -> dict[str, np.ndarray]:
    """One tile per material (the floor tile twice as large); cached, tiles are read-only."""
    out = {}
    for mat in MATERIAL_NAMES:
        n = texture_px if mat == "sediment" else max(64, texture_px // 2)
        out[mat] = _tile(mat, seed, n)
        out[mat].setflags(write=False)
    return out


# --------------------------------------------------------------------------- layout, scene


def _footprint(mesh: trimesh.Trimesh, x: float, y: float, yaw: float) -> np.ndarray:
    """2-D convex footprint corners of a mesh placed at (x, y, yaw)."""
    lo, hi = mesh.bounds[:, :2]
    c = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return c @ R.T + (x, y)


def _polygon_gap(p: np.ndarray, q: np.ndarray) -> float:
    """Distance between two convex polygons (k, 2), (m, 2) in order; 0 when they overlap."""
    for poly in (p, q):  # separating axes: the edge normals of both
        e = np.roll(poly, -1, axis=0) - poly
        n = np.stack([-e[:, 1], e[:, 0]], 1)
        a, b = p @ n.T, q @ n.T
        if np.any((a.max(0) < b.min(0)) | (b.max(0) < a.min(0))):
            break
    else:
        return 0.0

    def vertex_to_edges(v: np.ndarray, poly: np.ndarray) -> float:
        a, b = poly, np.roll(poly, -1, axis=0)
        ab = b - a
        t = np.clip(((v[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
        return float(np.linalg.norm(v[:, None] - (a + t[..., None] * ab), axis=-1).min())

    return min(vertex_to_edges(p, q), vertex_to_edges(q, p))


def random_layout(
    names: list[str],
    meshes: dict[str, trimesh.Trimesh],
    seed: int,
    max_radius: float = 0.85,
    clearance: tuple[float, float] = (0.03, 0.05),
    pivot: tuple[float, float] = (-0.60, 0.0),
    pivot_range: tuple[float, float] = (0.58, 1.17),
) -> dict[str, tuple[float, float, float]]:
    """A rejection-sampled layout with the default layout's constraints (spec section 5.4).

    Every footprint (its box about z) lies within ``max_radius`` of the tank axis, footprints
    keep ``clearance`` between them (the first value overall, the second next to a small
    object, size below 0.25 m), and every centre lies ``pivot_range`` (horizontally) from the
    sonar sweep's pivot, so that the fan covers it. Objects are placed largest first; when
    one finds no place, the whole layout is drawn again (deterministic per seed).
    """
    rng = stream(seed, "layout")
    order = sorted(names, key=lambda n: -OBJECT_SIZES[n])
    small = {n: OBJECT_SIZES[n] < 0.25 for n in names}
    for _attempt in range(100):
        placed: dict[str, tuple[float, float, float]] = {}
        prints: list[tuple[str, np.ndarray]] = []
        for name in order:
            for _ in range(1000):
                r, a = math.sqrt(rng.uniform(0, 1)) * max_radius, rng.uniform(-math.pi, math.pi)
                x, y = r * math.cos(a), r * math.sin(a)
                if not pivot_range[0] <= math.hypot(x - pivot[0], y - pivot[1]) <= pivot_range[1]:
                    continue
                fp = _footprint(meshes[name], x, y, math.radians(yaw := rng.uniform(-180, 180)))
                if np.max(np.hypot(fp[:, 0], fp[:, 1])) > max_radius:
                    continue
                if all(
                    _polygon_gap(fp, other) >= clearance[small[name] or small[o]]
                    for o, other in prints
                ):
                    placed[name] = (x, y, yaw)
                    prints.append((name, fp))
                    break
            else:
                break  # no place for this one: draw the whole layout again
        else:
            return placed
    raise ConfigError(f"random layout: could not place all of {order} (seed {seed})")


def build_scene(cfg: SceneConfig, seed: int, *, with_floor: bool = True) -> Scene:
    """Build the tank scene for a configuration and seed (deterministic)."""
    names = list(cfg.objects) if cfg.objects is not None else list(OBJECT_SIZES)
    local: dict[str, tuple] = {n: build_object(n, cfg, seed) for n in names}
    if cfg.layout == "default":
        layout = {n: DEFAULT_LAYOUT[n] for n in names}
    else:
        layout = random_layout(names, {n: v[0] for n, v in local.items()}, seed)
    floor, floor_mesh = build_floor(cfg, seed) if with_floor else (None, None)
    meshes, mats, inst = [], [], []
    if floor_mesh is not None:
        meshes.append(floor_mesh)
        mats.append(MATERIAL_NAMES.index("sediment"))
        inst.append(FLOOR_ID)
    meshes.append(_wall_mesh(cfg))
    mats.append(MATERIAL_NAMES.index("wall"))
    inst.append(WALL_ID)
    meshes.append(_surface_mesh(cfg))
    mats.append(MATERIAL_NAMES.index("water_surface"))
    inst.append(SURFACE_ID)
    objects = []
    for k, name in enumerate(names):
        mesh, size_def, size_axis = local[name]
        x, y, yaw = layout[name]
        R = trimesh.transformations.rotation_matrix(math.radians(yaw), (0, 0, 1))[:3, :3]
        fp = _footprint(mesh, x, y, math.radians(yaw))
        if floor is not None:
            # rest on the highest floor point under the footprint; the rock is embedded 20 mm
            gx = np.linspace(fp[:, 0].min(), fp[:, 0].max(), 9)
            gy = np.linspace(fp[:, 1].min(), fp[:, 1].max(), 9)
            GX, GY = np.meshgrid(gx, gy)
            z0 = float(np.max(floor.sample(GX.ravel(), GY.ravel())))
        else:
            z0 = 0.0
        if name == "rock":
            z0 -= 0.02
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = (x, y, z0)
        lo, hi = mesh.bounds
        world = mesh.copy().apply_transform(T)
        center = T[:3, :3] @ ((lo + hi) / 2) + T[:3, 3]
        size = OBJECT_SIZES[name]
        objects.append(
            SceneObject(
                name=name,
                mesh=world,
                material=OBJECT_MATERIAL[name],
                instance_id=2 + k,
                size=size,
                size_definition=size_def,
                center=center,
                rotation=R.copy(),
                extents=(hi - lo).astype(np.float64),
                size_axis=size_axis,
            )
        )
        meshes.append(world)
        mats.append(MATERIAL_NAMES.index(OBJECT_MATERIAL[name]))
        inst.append(2 + k)
    return Scene(
        meshes=meshes,
        mesh_material=np.asarray(mats, np.int32),
        mesh_instance=np.asarray(inst, np.int32),
        objects=objects,
        floor=floor,
        textures=build_textures(seed, cfg.texture_px),
        tank_radius=cfg.tank_radius_m,
        water_depth=cfg.water_depth_m,
    )


def custom_scene(
    meshes: list[trimesh.Trimesh], materials: list[str], textures: dict | None = None
) -> Scene:
    """A scene of arbitrary meshes (tests: analytic primitives); instance ids 2, 3, ..."""
    for m in materials:
        if m not in MATERIALS:
            raise ConfigError(f"unknown material {m!r}")
    tex = (
        textures
        if textures is not None
        else {
            m: np.broadcast_to(np.asarray(MATERIALS[m]["albedo"], np.float32), (4, 4, 3)).copy()
            for m in MATERIAL_NAMES
        }
    )
    return Scene(
        meshes=list(meshes),
        mesh_material=np.asarray([MATERIAL_NAMES.index(m) for m in materials], np.int32),
        mesh_instance=np.arange(2, 2 + len(meshes), dtype=np.int32),
        objects=[],
        floor=None,
        textures=tex,
    )
