"""Shared set-up of the fusion pipeline tests (test-double backend on the analytic scene)."""

from __future__ import annotations

import numpy as np
import torch

from sonar_mast3r.fusion import sim3
from sonar_mast3r.fusion.config import FusionConfig
from sonar_mast3r.fusion.pipeline import Pipeline
from tests.doubles import (
    AnalyticDepthDouble,
    GroundTruthPointmapDouble,
    register_dataset,
    synthetic_dataset,
)

SMALL = {
    "rectify": {"width": 96, "height": 72},
    "matching": {"query_stride": 2, "radius": 2, "dilation_max": 3},
    "graph": {"candidate_max_distance": 0.35},
}


def small_config(**over) -> FusionConfig:
    data = {k: dict(v) for k, v in SMALL.items()}
    for k, v in over.items():
        data.setdefault(k, {}).update(v)
    return FusionConfig.model_validate(data)


def build(
    dataset=None, config: FusionConfig | None = None, *, needs_pose=False, outliers=0.1, seed=0
) -> tuple[Pipeline, object]:
    ds = dataset if dataset is not None else synthetic_dataset(30, path_length=1.0)
    cfg = config or small_config()
    rect = cfg.rectify.setup(ds.optical.camera)
    model = GroundTruthPointmapDouble(rect.camera, needs_pose=needs_pose, seed=seed)
    register_dataset(model, ds, rect)
    pipe = cfg.setup(model, AnalyticDepthDouble(outliers=outliers, seed=seed), ds.optical.camera)
    return pipe, ds


def keyframe_errors(pipe: Pipeline, ds) -> dict[str, np.ndarray]:
    """Per keyframe: metric depth ratio (median of map depth / true depth), position errors of
    the final poses and of the arm poses against the true poses."""
    true = ds.ground_truth.camera_poses
    ratio, e_opt, e_arm = [], [], []
    for kf in pipe.map.keyframes:
        Tw = pipe.world_pose(kf.keyframe_id)
        gt = torch.as_tensor(pipe.rectifier.depth(ds.optical.frames[kf.frame_index].depth))
        d = kf.X.norm(dim=-1) * float(sim3.scale(Tw))
        ratio.append(float((d / gt.reshape(-1)).nanmedian()))
        Tt = true[kf.frame_index]
        e_opt.append(np.linalg.norm(sim3.translation(Tw).numpy() - Tt[:3, 3]))
        e_arm.append(np.linalg.norm(kf.T_WC[:3, 3] - Tt[:3, 3]))
    return {"ratio": np.array(ratio), "opt": np.array(e_opt), "arm": np.array(e_arm)}
