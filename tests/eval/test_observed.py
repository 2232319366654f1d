"""The observed part of the GT surface: first hits of camera and sonar rays."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sonar_mast3r.eval.evaluate import EvalConfig, PreparedGroundTruth
from sonar_mast3r.eval.metrics import sample_surface, surface_metrics
from sonar_mast3r.eval.observed import camera_rays, first_hits, observed_mask, sonar_rays
from sonar_mast3r.io.camera import PinholeCamera
from sonar_mast3r.io.sonar import SonarGeometry


def _looking_down(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z -> world -z
    T[:3, 3] = [x, y, z]
    return T


def test_a_box_seen_from_above_hides_its_bottom():
    box = trimesh.creation.box(extents=[0.2, 0.1, 0.1])  # centred at 0: z in [-0.05, 0.05]
    samples = sample_surface(box, 0.004)
    cam = PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5)
    hits = first_hits(box, np.stack([_looking_down(x, 0.0, 0.6) for x in (-0.2, 0.0, 0.2)]),
                      camera_rays(cam, 1))  # fmt: skip
    seen = observed_mask(samples, hits, 0.01)
    top, bottom = samples[:, 2] > 0.049, samples[:, 2] < -0.049
    assert seen[top].mean() > 0.95 and not seen[bottom].any()
    # completeness over what was seen: a reconstruction of the top alone is complete there
    m = surface_metrics(samples[top], samples, (0.01,), observed=seen)
    assert m.n_gt_samples == seen.sum() and m.n_gt_whole == len(samples)
    assert m.recall["1cm"] > m.recall_whole["1cm"] and m.recall_whole["1cm"] < 0.6
    assert m.completeness.mean < m.completeness_whole.mean


def test_sonar_rays_span_the_fan_and_the_range_window_applies():
    g = SonarGeometry(n_beams=8, elevation_aperture=np.deg2rad(20.0))
    rays = sonar_rays(g, beam_stride=1, n_elevation=4)
    assert rays.shape == (32, 3) and np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.abs(np.arcsin(rays[:, 2])).max() < np.deg2rad(10.0)
    wall = trimesh.creation.box(extents=[0.01, 4.0, 4.0])
    wall.apply_translation([1.0, 0.0, 0.0])  # 1 m ahead of a sonar at the origin
    near = first_hits(wall, np.eye(4)[None], rays, 0.1, 2.0)
    assert len(near) == 32 and np.allclose(near[:, 0], 0.995)
    assert len(first_hits(wall, np.eye(4)[None], rays, 0.1, 0.9)) == 0  # beyond max range


def test_observed_completeness_on_a_simulated_dataset(sim_dataset):
    whole = PreparedGroundTruth.from_dataset(sim_dataset, EvalConfig(completeness="whole"))
    assert whole.observed is None
    prep = PreparedGroundTruth.from_dataset(sim_dataset)
    assert 0.5 < prep.observed.mean() < 0.99  # the floor seen, undersides and walls not all
    # the downward faces of the objects are never seen from above
    obj = prep.object_samples
    below = obj[:, 2] < np.quantile(obj[:, 2], 0.02)
    assert prep.object_observed[below].mean() < 0.5 < prep.object_observed.mean()
    # the truth itself, seen part only, is complete over the observed surface
    m = surface_metrics(prep.samples[prep.observed], prep.samples, (0.01,), observed=prep.observed)
    assert m.recall["1cm"] == pytest.approx(1.0) and m.recall_whole["1cm"] < 1.0
    from sonar_mast3r.eval.evaluate import evaluate_points
    from sonar_mast3r.eval.report import summary_markdown

    res = evaluate_points(prep.samples[prep.observed][::50], prep)
    assert res.scene.n_gt_samples == prep.observed.sum() < res.scene.n_gt_whole
    assert "the camera or the sonar saw" in summary_markdown(res)
