"""Tests of the classical stereo backend on synthetic pairs (textured plane, known pose)."""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import pytest
import torch

from sonar_mast3r.models.base import PointmapModel
from sonar_mast3r.models.stereo import (
    StereoConfig,
    StereoModel,
    dense_descriptors,
    haze_weight,
    load_stereo_config,
    local_contrast,
    triangulate_midpoint,
)

W, H = 512, 384
F_PX = 300.0
K_NP = np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1]])


@functools.lru_cache(maxsize=4)
def _texture(seed: int = 0, size: int = 1024) -> np.ndarray:
    """A fractal gray texture in [0, 1] (sum of blurred noise at four scales), 1 texel = 2 mm."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for sigma in (1, 2, 4, 8):
        n = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma)
        tex += n / n.std()
    return np.clip(0.5 + 0.12 * tex, 0, 1)


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
    }[axis]


def render_plane(tex: np.ndarray, T_cam: np.ndarray, n: np.ndarray, dist: float):
    """Ray-cast the plane ``n . X = dist`` (frame of camera i) seen by a camera at ``T_cam``.

    ``T_cam`` is the camera's pose in frame i. Returns (uint8 RGB (H, W, 3), ray-length depth
    (H, W)). The texture is laid on the plane with 1 texel per 2 mm, centred on the plane's
    foot point.
    """
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack(((u - K_NP[0, 2]) / F_PX, (v - K_NP[1, 2]) / F_PX, np.ones_like(u, float)), -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    R, t = T_cam[:3, :3], T_cam[:3, 3]
    dw = d @ R.T
    s = (dist - n @ t) / (dw @ n)
    X = t + s[..., None] * dw
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    foot = n * dist
    a = (X - foot) @ e1 * 500 + tex.shape[1] / 2
    b = (X - foot) @ e2 * 500 + tex.shape[0] / 2
    g = cv2.remap(tex, a.astype(np.float32), b.astype(np.float32), cv2.INTER_LINEAR)
    img = np.clip(g * 255 + 0.5, 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, -1), s.astype(np.float32)


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """uint8 (H, W, 3) -> (1, 3, H, W) in [-1, 1]."""
    return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 127.5 - 1.0


def make_pair(seed: int = 0, baseline: float = 0.05):
    """Camera i looks at a tilted plane 0.6 m away; camera j is shifted and rotated."""
    tex = _texture(seed)
    n = _rot("x", 20) @ np.array([0.0, 0.0, 1.0])
    dist = 0.6
    T_ij = np.eye(4)
    T_ij[:3, :3] = _rot("y", -2.0) @ _rot("x", 1.0)
    T_ij[:3, 3] = [baseline, 0.2 * baseline, 0.1 * baseline]
    img_i, depth_i = render_plane(tex, np.eye(4), n, dist)
    img_j, depth_j = render_plane(tex, T_ij, n, dist)
    return img_i, img_j, depth_i, depth_j, T_ij


@pytest.fixture(scope="module")
def pair():
    return make_pair()


@pytest.fixture(scope="module")
def model():
    return StereoModel()


@pytest.fixture(scope="module")
def pred(model, pair):
    img_i, img_j, _, _, T_ij = pair
    return _predict(model, img_i, img_j, T_ij)


def _predict(model, img_i, img_j, T_ij):
    return model.predict(
        to_tensor(img_i),
        to_tensor(img_j),
        torch.from_numpy(T_ij)[None],
        torch.from_numpy(K_NP)[None],
    )


def _rel_depth_error(X: torch.Tensor, depth: np.ndarray) -> np.ndarray:
    return np.abs(X.norm(dim=-1).numpy() - depth) / depth


def test_backend_contract(model, pred):
    p = pred
    assert isinstance(model, PointmapModel)
    assert model.name == "stereo" and model.needs_pose and model.desc_dim == 24
    for name in ("X_ii", "X_ji"):
        assert getattr(p, name).shape == (1, H, W, 3)
    for name in ("C_i", "C_j", "Q_i", "Q_j"):
        assert getattr(p, name).shape == (1, H, W)
    for name in ("D_i", "D_j"):
        d = getattr(p, name)
        assert d.shape == (1, H, W, 24)
        assert torch.allclose(d.norm(dim=-1), torch.ones(1, H, W), atol=1e-4)
    for v in (p.X_ii, p.X_ji, p.C_i, p.C_j, p.Q_i, p.Q_j, p.D_i):
        assert torch.isfinite(v).all() and v.dtype == torch.float32
    assert p.C_i.min() >= 1.0 and p.C_i.max() <= 1.0 + model.config.c_gain
    assert p.Q_i.min() >= 0.0 and p.Q_i.max() <= model.config.q_max
    # X_ii lies exactly on the pixel rays (positive z, same direction as K^-1 [u, v, 1]).
    u = torch.arange(W, dtype=torch.float32)
    x_over_z = p.X_ii[0, 10, :, 0] / p.X_ii[0, 10, :, 2]
    assert torch.allclose(x_over_z, (u - K_NP[0, 2]) / F_PX, atol=1e-5)


def test_depth_of_textured_plane(pair, pred):
    _, _, depth_i, depth_j, T_ij = pair
    p = pred
    conf = p.C_i[0].numpy() > 2.0
    assert conf.mean() > 0.8
    rel = _rel_depth_error(p.X_ii[0], depth_i)
    assert np.median(rel[conf]) < 0.02
    # X_ji: image j's pixels, expressed in frame i; back in frame j they match j's depth.
    T_ji = torch.from_numpy(np.linalg.inv(T_ij)).float()
    X_jj = p.X_ji[0] @ T_ji[:3, :3].T + T_ji[:3, 3]
    conf_j = p.C_j[0].numpy() > 2.0
    assert conf_j.mean() > 0.8
    assert np.median(_rel_depth_error(X_jj, depth_j)[conf_j]) < 0.02


def test_zero_baseline_has_no_confidence(model, pair):
    """A frame paired with itself (or a pure rotation): no depth, C = 1, X at fallback depth."""
    img_i, _, _, _, _ = pair
    rot = np.eye(4)
    rot[:3, :3] = _rot("y", 3.0)
    for T in (np.eye(4), rot):
        p = _predict(model, img_i, img_i, T)
        assert torch.equal(p.C_i, torch.ones_like(p.C_i))
        assert torch.equal(p.C_j, torch.ones_like(p.C_j))
        depth = p.X_ii.norm(dim=-1)
        assert torch.allclose(depth, torch.full_like(depth, model.config.fallback_depth))
        assert p.Q_i.mean() > 1.0  # descriptors of a textured image stay usable


def test_tiny_baseline_gives_low_confidence(model):
    """1 mm of baseline at 0.6 m: the triangulation angle is ~0.1 deg, depth is unreliable."""
    img_i, img_j, _, _, T_ij = make_pair(baseline=0.001)
    p = _predict(model, img_i, img_j, T_ij)
    assert (p.C_i > 2.0).float().mean() < 0.05


def test_wrong_pose_is_flagged(model, pair, pred):
    """Flow that contradicts the given baseline (epipolar geometry) must not be trusted."""
    img_i, img_j, _, _, T_ij = pair
    good = pred
    T_bad = T_ij.copy()
    T_bad[:3, 3] = [0.0, 0.05, 0.0]  # claimed vertical motion; the images moved sideways
    bad = _predict(model, img_i, img_j, T_bad)
    assert (bad.C_i > 2.0).float().mean() < 0.1 < (good.C_i > 2.0).float().mean()


def _degrade(img: np.ndarray, contrast: float, noise: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = 128.0 + contrast * (img.astype(np.float64) - 128.0)
    return np.clip(
        x + noise * 255.0 * rng.standard_normal(img.shape[:2])[..., None], 0, 255
    ).astype(np.uint8)


def test_confidence_collapses_as_texture_fades(model, pair):
    """Lower contrast + sensor noise (what turbidity does): confidences fall to the floor."""
    img_i, img_j, depth_i, _, T_ij = pair
    mean_c, frac_conf, mean_q = [], [], []
    for contrast in (1.0, 0.3, 0.1, 0.03, 0.01):
        a = _degrade(img_i, contrast, 0.01, 1)
        b = _degrade(img_j, contrast, 0.01, 2)
        p = _predict(model, a, b, T_ij)
        conf = p.C_i[0].numpy() > 2.0
        mean_c.append(p.C_i.mean().item())
        mean_q.append(p.Q_i.mean().item())
        frac_conf.append(conf.mean())
        if conf.sum() > 1000:  # what remains confident is still right
            assert np.median(_rel_depth_error(p.X_ii[0], depth_i)[conf]) < 0.03
    assert all(np.diff(mean_c) < 0) and all(np.diff(mean_q) < 0)
    assert frac_conf[0] > 0.8 and frac_conf[-1] < 0.02
    assert mean_c[-1] < 1.2


def test_blur_lowers_confidence(model, pair, pred):
    img_i, img_j, _, _, T_ij = pair
    sharp = pred
    blur = [cv2.GaussianBlur(x, (0, 0), 12.0) for x in (img_i, img_j)]
    soft = _predict(model, *blur, T_ij)
    assert soft.C_i.mean() < 0.5 * sharp.C_i.mean()
    assert soft.Q_i.mean() < 0.5 * sharp.Q_i.mean()


def test_unrelated_images_give_no_confidence(model, pair):
    """Two different textures (no true correspondence) must not produce confident geometry."""
    img_i, _, _, _, T_ij = pair
    other = render_plane(_texture(7), T_ij, np.array([0.0, 0.0, 1.0]), 0.6)[0]
    p = _predict(model, img_i, other, T_ij)
    assert (p.C_i > 2.0).float().mean() < 0.05


def test_descriptors_match_under_shift_and_photometric_change():
    g = _texture(3)[:384, :512].astype(np.float32)
    d0 = dense_descriptors(g)
    shifted = np.roll(g, (4, 7), axis=(0, 1)) * 0.5 + 0.2  # moved, darker, lower contrast
    d1 = dense_descriptors(shifted.astype(np.float32))
    inner = (slice(40, 340), slice(40, 470))
    same = (d0[inner] * np.roll(d1, (-4, -7), axis=(0, 1))[inner]).sum(-1)
    off = (d0[inner] * np.roll(d1, (-4, -9), axis=(0, 1))[inner]).sum(-1)
    assert np.median(same) > 0.99
    assert np.median(off) < np.median(same) - 0.1
    assert np.allclose(np.linalg.norm(d0, axis=-1), 1.0, atol=1e-5)
    flat = dense_descriptors(np.full((32, 32), 0.5, np.float32))
    assert np.allclose(np.linalg.norm(flat, axis=-1), 1.0, atol=1e-5)


def test_batch_equals_single(model, pair, pred):
    img_i, img_j, _, _, T_ij = pair
    a = torch.cat([to_tensor(img_i)] * 2)
    b = torch.cat([to_tensor(img_j), to_tensor(img_i)])
    T = torch.from_numpy(np.stack([T_ij, np.eye(4)]))
    K = torch.from_numpy(K_NP).expand(2, 3, 3)
    p = model.predict(a, b, T, K)
    single = pred
    assert torch.allclose(p.X_ii[0], single.X_ii[0], atol=1e-5)
    assert torch.allclose(p.C_j[0], single.C_j[0], atol=1e-5)
    assert torch.equal(p.C_i[1], torch.ones(H, W))
    # Encodings are reusable: predict_encoded(enc_i, enc_j) == predict(img_i, img_j).
    enc = model.encode(to_tensor(img_i)), model.encode(to_tensor(img_j))
    again = model.predict_encoded(*enc, torch.from_numpy(T_ij)[None], torch.from_numpy(K_NP)[None])
    assert torch.equal(again.C_i, single.C_i)


def test_triangulate_midpoint_exact():
    X = torch.tensor([[0.1, -0.2, 0.8]], dtype=torch.float64)
    t = torch.tensor([[0.05, 0.01, 0.0]], dtype=torch.float64)
    d_a = (X / X.norm()).view(1, 1, 1, 3)
    d_b = ((X - t) / (X - t).norm()).view(1, 1, 1, 3)
    s_a, s_b, _ = triangulate_midpoint(d_a, d_b, t)
    assert torch.allclose(s_a.flatten(), X.norm().view(1), atol=1e-9)
    assert torch.allclose(s_b.flatten(), (X - t).norm().view(1), atol=1e-9)


def test_missing_pose_and_bad_shapes_raise(model, pair):
    img = to_tensor(pair[0])
    with pytest.raises(ValueError, match="T_ij"):
        model.predict(img, img)
    with pytest.raises(ValueError, match="B=1"):
        model.predict(img, img, torch.eye(4).expand(2, 4, 4), torch.from_numpy(K_NP)[None])
    with pytest.raises(ValueError, match="finite"):
        model.predict(img, img, torch.full((1, 4, 4), float("nan")), torch.from_numpy(K_NP)[None])
    with pytest.raises(ValueError, match="B, 3, H, W"):
        model.encode(img[:, :1])


def test_config_preset_and_errors(tmp_path):
    from sonar_mast3r.errors import ConfigError
    from sonar_mast3r.models.stereo import default_config_path

    assert load_stereo_config(default_config_path()) == StereoConfig()
    assert load_stereo_config() == StereoConfig()
    fast = load_stereo_config(default_config_path().with_name("stereo_fast.yaml"))
    assert fast == StereoConfig(flow_preset="fast", flow_smoothness=None, flow_upsample_width=None)
    assert load_stereo_config("stereo_fast") == fast  # a packaged preset by name
    with pytest.raises(ConfigError, match="cannot read"):
        load_stereo_config("stereo_slowest")
    bad = tmp_path / "bad.yaml"
    bad.write_text("flow_preset: slowest\n")
    with pytest.raises(ConfigError, match="flow_preset"):
        load_stereo_config(bad)
    bad.write_text("no_such_option: 1\n")
    with pytest.raises(ConfigError, match="no_such_option"):
        load_stereo_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_stereo_config(tmp_path / "missing.yaml")
    cfg = StereoConfig(desc_scales=((1.0, 1), (3.0, 4)))
    assert cfg.setup().desc_dim == 16


def test_flat_images_give_floor_outputs(model, pair):
    """A featureless frame (e.g. the haze at preset H up close): finite, C = 1, Q = 0."""
    _, _, _, _, T_ij = pair
    flat = np.full((H, W, 3), 150, np.uint8)
    p = _predict(model, flat, flat, T_ij)
    assert torch.allclose(p.C_i, torch.ones_like(p.C_i)) and p.Q_i.max() < 1e-3
    assert torch.isfinite(p.X_ii).all() and torch.isfinite(p.X_ji).all()
    assert torch.allclose(p.D_i.norm(dim=-1), torch.ones(1, H, W), atol=1e-5)


@pytest.mark.parametrize(
    ("field", "value", "getter", "preset_value", "bad"),
    [
        # 0 refines DIS at the flow image's resolution (medium stops one level above)
        ("flow_finest_scale", 0, "getFinestScale", 1, -1),
        # medium's own variational smoothness (the default is a weaker 5)
        ("flow_smoothness", 5.0, "getVariationalRefinementAlpha", 20.0, 0.0),
    ],
)
def test_dis_options(pair, field, value, getter, preset_value, bad):
    """The DIS options reach OpenCV (None keeps the preset's value); the textured plane's depth
    stays right with them."""
    preset = StereoConfig(**{field: None}).setup()
    assert getattr(preset._flow_engine(), getter)() == preset_value
    model = StereoConfig(**{field: value}).setup()
    assert getattr(model._flow_engine(), getter)() == value
    img_i, img_j, depth_i, _, T_ij = pair
    p = _predict(model, img_i, img_j, T_ij)
    conf = p.C_i[0].numpy() > 2.0
    assert conf.mean() > 0.8
    assert np.median(_rel_depth_error(p.X_ii[0], depth_i)[conf]) < 0.02
    with pytest.raises(ValueError):
        StereoConfig(**{field: bad})


def test_narrow_images_are_upsampled_for_the_flow(pair):
    """A 256 px image runs its flow at 512 px (``flow_upsample_width``); outputs keep its size."""
    from sonar_mast3r.models.stereo import scale_intrinsics

    img_i, img_j, depth_i, _, T_ij = pair
    h, w = H // 2, W // 2
    a, b, d = (cv2.resize(x, (w, h), interpolation=cv2.INTER_AREA) for x in (img_i, img_j, depth_i))
    K2 = scale_intrinsics(torch.from_numpy(K_NP)[None], 0.5, 0.5)
    for up, flow_shape in ((512, (H, W)), (None, (h, w))):
        m = StereoConfig(flow_upsample_width=up).setup()
        assert m.encode(to_tensor(a)).features.flow_images[0].shape == flow_shape
        p = m.predict(to_tensor(a), to_tensor(b), torch.from_numpy(T_ij)[None], K2)
        assert p.X_ii.shape == (1, h, w, 3) and p.C_i.shape == (1, h, w)
        conf = p.C_i[0].numpy() > 2.0
        assert conf.mean() > 0.8
        assert np.median(_rel_depth_error(p.X_ii[0], d)[conf]) < 0.01


def _hazy(img: np.ndarray, contrast: float, noise: float, seed: int) -> np.ndarray:
    """What murky water does to the image, roughly: a bright, smooth lamp glow (the
    backscatter veil) over a faint copy of the scene's texture, plus sensor noise."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0, 1, W)[None, :]
    v = np.linspace(0, 1, H)[:, None]
    glow = 150 + 70 * np.exp(-((u - 0.5) ** 2 + (v - 0.6) ** 2) / 0.08)
    x = glow + contrast * (img[..., 0].astype(np.float64) - 128)
    x += noise * 255 * rng.standard_normal(x.shape)
    return np.repeat(np.clip(x, 0, 255).astype(np.uint8)[..., None], 3, -1)


def test_local_contrast_removes_the_veil():
    img_i = make_pair()[0]
    hazy = _hazy(img_i, 0.03, 0.002, 1)[..., 0].astype(np.float32) / 255
    clear = img_i[..., 0].astype(np.float32) / 255
    assert haze_weight(hazy, 8.0, (0.006, 0.012)) == 1.0
    assert haze_weight(clear, 8.0, (0.006, 0.012)) == 0.0
    out = local_contrast(hazy, 16.0)
    assert out.shape == hazy.shape and out.dtype == np.float32
    assert out.min() >= 0.0 and out.max() <= 1.0
    # a linear veil gradient with noise and no texture comes out flat mid-gray (inside the
    # border, where the window's reflection bends the ramp)
    rng = np.random.default_rng(3)
    ramp = np.tile((0.4 + 0.5 * np.linspace(0, 1, W)).astype(np.float32), (H, 1))
    ramp += rng.normal(0, 0.002, ramp.shape).astype(np.float32)
    flat = local_contrast(ramp, 16.0)[64:-64, 64:-64]
    blocks = flat[: flat.shape[0] // 32 * 32, : flat.shape[1] // 32 * 32]
    blocks = blocks.reshape(flat.shape[0] // 32, 32, flat.shape[1] // 32, 32).mean((1, 3))
    assert np.abs(blocks - 0.5).max() < 0.02

    def local_std(x):
        mu = cv2.GaussianBlur(x, (0, 0), 8)
        return np.median(np.sqrt(np.maximum(cv2.GaussianBlur((x - mu) ** 2, (0, 0), 8), 0)))

    assert local_std(out) > max(0.08, 10 * local_std(hazy))


def test_haze_normalisation_on_a_hazy_pair(pair):
    """Faint texture under a glow: the locally normalised flow images give at least as many
    confident pixels, and those are more accurate; clear images are left as they were."""
    img_i, img_j, depth_i, _, T_ij = pair
    base = StereoModel(load_stereo_config())
    haze = StereoModel(load_stereo_config().model_copy(update={"haze_sigma": 8.0}))
    a, b = _hazy(img_i, 0.05, 0.004, 1), _hazy(img_j, 0.05, 0.004, 2)
    res = {}
    for name, m in (("base", base), ("haze", haze)):
        p = _predict(m, a, b, T_ij)
        conf = p.C_i[0].numpy() > 2.0
        res[name] = (conf.mean(), np.median(_rel_depth_error(p.X_ii[0], depth_i)[conf]))
    assert res["haze"][0] >= res["base"][0] > 0.01
    assert res["haze"][1] < 0.8 * res["base"][1]
    clear_base = _predict(base, img_i, img_j, T_ij)
    clear_haze = _predict(haze, img_i, img_j, T_ij)
    assert torch.equal(clear_base.X_ii, clear_haze.X_ii)


def test_haze_config_is_checked():
    with pytest.raises(ValueError, match="haze_texture"):
        StereoConfig(haze_texture=(0.02, 0.01))
    with pytest.raises(ValueError, match="desc_scales"):
        StereoConfig(desc_scales=())
    with pytest.raises(ValueError, match="desc_scales"):
        StereoConfig(desc_scales=((1.0, 0),))
    with pytest.raises(ValueError, match="min_depth"):
        StereoConfig(min_depth=5.0, max_depth=1.0)
    assert load_stereo_config("stereo_turbid").haze_sigma == 8.0
