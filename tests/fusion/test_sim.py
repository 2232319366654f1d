"""Fusion on the simulator's tank (sim_factory fixture) with the ground-truth test-double backend.

The camera timing offsets are set to zero: the tiny simulator config compresses a 3-minute
trajectory into a few seconds and scales the 60 ms logging latency with it, which would put the
measured poses tens of centimetres away from the true ones (reported to the simulator owner).
"""

from __future__ import annotations

import numpy as np

from sonar_mast3r.fusion.pipeline import GridDepth, run_offline
from tests.doubles import GroundTruthPointmapDouble, register_dataset
from tests.fusion.helpers import small_config

SIM = {
    "camera_frames": 16,
    "sonar_frames": 4,
    "resolution": (128, 96),
    "timing__cam_latency_s": 0.0,
    "timing__cam_jitter_s": 0.0,
}


def test_recovery_engages_and_run_completes_at_preset_H(sim_factory) -> None:
    ds = sim_factory(preset="H", **SIM)
    cfg = small_config(rectify={"width": 96, "height": 72})
    rect = cfg.rectify.setup(ds.optical.camera)
    model = GroundTruthPointmapDouble(rect.camera)
    register_dataset(model, ds, rect)
    pipe = cfg.setup(model, GridDepth(ds.ground_truth.occupancy, subvoxel=True), ds.optical.camera)
    res = run_offline(pipe, ds.optical.frames)
    modes = [r.mode for r in res]
    assert len(res) == len(ds.optical.frames)
    assert "recovery" in modes  # the camera loses the keyframe in the haze ...
    assert modes[-1] != "init" and len(pipe.map) >= 2  # ... and the run never stalls
    assert all(r.ms.get("total", 0) > 0 for r in res)
    pts, _, _ = pipe.point_cloud()
    assert np.isfinite(pts).all()
