"""The optical-only baseline on the analytic test-double scene (tests/doubles.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sonar_mast3r.eval.optical_only import OpticalOnlyConfig, optical_only
from sonar_mast3r.eval.rundir import load_run
from sonar_mast3r.eval.trajectory import trajectory_errors
from sonar_mast3r.fusion.config import FusionConfig, ThresholdConfig
from sonar_mast3r.optical.rectify import RectifyConfig
from tests.doubles import GroundTruthPointmapDouble, synthetic_dataset


@pytest.mark.slow
def test_tracks_an_unscaled_backend_up_to_a_similarity(tmp_path, one_thread):
    ds = synthetic_dataset(10, width=96, height=72, fisheye=False, seed=1)
    # a keyframe every few frames (tau_k high) so the similarity fit has several poses
    fc = FusionConfig(
        rectify=RectifyConfig(width=96, height=72), thresholds=ThresholdConfig(tau_k=0.7)
    )
    cfg = OpticalOnlyConfig(fusion=fc)
    rect = fc.rectify.setup(ds.optical.camera)
    model = GroundTruthPointmapDouble(rect.camera, scale_range=(0.5, 2.0), noise=0.002, seed=2)
    true = ds.ground_truth.camera_poses
    for f, T in zip(ds.optical.frames, true, strict=True):
        model.register(rect.image(f.image), T, rect.depth(f.depth))
    info = optical_only(ds.optical.frames, ds.optical.camera, model, tmp_path, cfg)
    assert info["produced"] and info["n_keyframes"] >= 2
    assert json.loads((tmp_path / "run.json").read_text())["metric"] is False
    run = load_run(tmp_path)
    assert run.frame_modes.get("lost", 0) == 0
    idx = [int(np.argmin(np.abs(ds.optical.timestamps() - t))) for t in run.keyframe_times]
    m, _ = trajectory_errors(run.keyframe_poses, true[idx], "sim3")
    # keyframes cover a 0.5 m path: after the similarity the error is a few mm
    assert m.ate_rmse < 0.02
    # the map is in the first keyframe's frame, not the world: unaligned it is far off
    m0, _ = trajectory_errors(run.keyframe_poses, true[idx], "none")
    assert m0.ate_rmse > 0.1
