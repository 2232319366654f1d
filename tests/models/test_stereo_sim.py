"""The stereo backend on simulated tank frames (fisheye, rectified to pinhole): depth against
ground truth in clear water, and confidences that collapse in turbid water (preset H).

One simulated approach to the rock (0.8 m -> 0.3 m standoff with an orbit, 16 frames about 1 s
apart) whose first half is rendered at preset H (a turbid gap) and second half in clear water
(preset A): one simulation serves both checks. The per-preset A..H figures on the same frames
come from ``benchmarks/stereo.py --sim``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.models.stereo import StereoModel

H_NTU = 12.39
SIM_ARGS = {
    "preset": "A",
    "camera_frames": 16,
    "sonar_frames": 0,
    "turbid_gap": (0, 8, H_NTU),
    "trajectory__object_centric__objects": ["rock"],
}
PAIRS = {"H": [(2, 4), (4, 6), (5, 7)], "A": [(8, 10), (10, 12), (12, 14)]}


def _pairs(ds, model: StereoModel, pairs):
    """Predict PAIRS with the true relative poses; yield (prediction, GT ray depth)."""
    from sonar_mast3r.optical.rectify import Rectifier, RectifyConfig

    cam = ds.optical.camera
    rect = Rectifier(cam, RectifyConfig(width=cam.width, height=cam.height))
    K = torch.from_numpy(rect.camera.K)[None]
    T_W = ds.ground_truth.camera_poses
    for i, j in pairs:
        fi, fj = ds.optical.frames[i], ds.optical.frames[j]
        ri, rj = rect(fi.image, fi.depth), rect(fj.image, fj.depth)
        imgs = [
            torch.from_numpy(r.image).permute(2, 0, 1)[None].float() / 127.5 - 1 for r in (ri, rj)
        ]
        T_ij = torch.from_numpy(np.linalg.inv(T_W[i]) @ T_W[j])[None]
        yield model.predict(*imgs, T_ij, K), ri.depth


@pytest.fixture(scope="module")
def clear_and_turbid(sim_factory):
    model = StereoModel()
    ds = sim_factory(**SIM_ARGS)
    out = {}
    for preset, pairs in PAIRS.items():
        rel, conf, c_mean, q_mean = [], [], [], []
        for p, gt in _pairs(ds, model, pairs):
            ok = np.isfinite(gt) & (gt > 0)
            d = p.X_ii[0].norm(dim=-1).numpy()
            C = p.C_i[0].numpy()
            sel = ok & (C > 2.0)
            rel.append(np.abs(d[sel] - gt[sel]) / gt[sel])
            conf.append(sel.mean())
            c_mean.append(C.mean())
            q_mean.append(p.Q_i.mean().item())
        out[preset] = {
            "rel": np.concatenate(rel),
            "conf": float(np.mean(conf)),
            "C": float(np.mean(c_mean)),
            "Q": float(np.mean(q_mean)),
        }
    return out


@pytest.mark.slow
def test_clear_water_depth_against_ground_truth(clear_and_turbid):
    a = clear_and_turbid["A"]
    assert a["conf"] > 0.05  # a useful share of the image is confident
    assert np.median(a["rel"]) < 0.05


@pytest.mark.slow
def test_confidence_collapses_in_turbid_water(clear_and_turbid):
    a, h = clear_and_turbid["A"], clear_and_turbid["H"]
    assert h["conf"] < 0.01 < a["conf"]
    assert h["C"] < a["C"]
    assert h["Q"] < 0.5 * a["Q"]
