"""End-to-end fusion with the ground-truth test-double backend on the analytic scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sonar_mast3r.errors import ConfigError
from sonar_mast3r.fusion.config import FusionConfig, load_fusion_config
from sonar_mast3r.fusion.pipeline import run_offline, run_realtime
from tests.doubles import synthetic_dataset
from tests.fusion.helpers import build, keyframe_errors, small_config


def test_metric_scale_and_keyframe_poses() -> None:
    pipe, ds = build()
    res = run_offline(pipe, ds.optical.frames)
    assert res[0].mode == "keyframe"
    assert len(pipe.map) >= 2
    # the double draws a random scale per pair: s_m must undo it every time
    assert np.std([r.s_m for r in res]) > 0.2
    err = keyframe_errors(pipe, ds)
    assert np.all(np.abs(err["ratio"] - 1) < 0.02), err["ratio"]
    # final poses within the arm-pose noise (3 mm per axis)
    rms_opt = np.sqrt(np.mean(err["opt"] ** 2))
    rms_arm = np.sqrt(np.mean(err["arm"] ** 2))
    assert rms_opt < rms_arm + 0.003, (rms_opt, rms_arm)
    pts, cols, ids = pipe.point_cloud()
    assert len(pts) > 1000 and cols.dtype == np.uint8 and set(ids) == set(range(len(pipe.map)))


def test_turbid_gap_splits_graph_and_both_parts_are_optimized_and_aligned() -> None:
    ds = synthetic_dataset(44, path_length=1.9, haze_frames=(16, 26), seed=1)
    pipe, _ = build(ds)
    res = run_offline(pipe, ds.optical.frames)
    modes = [r.mode for r in res]
    assert "recovery" in modes[16:27]
    comps = pipe.graph.components()
    assert len(comps) >= 2
    pre = [k.keyframe_id for k in pipe.map.keyframes if k.frame_index < 16]
    post = [k.keyframe_id for k in pipe.map.keyframes if k.frame_index >= 26]
    assert len(pre) >= 2 and len(post) >= 2
    assert pipe.map.component_of[pre[0]] != pipe.map.component_of[post[-1]]
    solved = {
        c[0]
        for rep in pipe.solve_reports
        for c, it in zip(rep.components, rep.iterations, strict=True)
        if it > 0
    }
    assert pipe.map.component_of[pre[-1]] in solved and pipe.map.component_of[post[-1]] in solved
    assert set(pipe.map.alignment) == {c[0] for c in comps}
    err = keyframe_errors(pipe, ds)
    assert np.all(np.abs(err["ratio"] - 1) < 0.02)
    assert np.sqrt(np.mean(err["opt"] ** 2)) < np.sqrt(np.mean(err["arm"] ** 2)) + 0.003


def test_pose_needing_backend_initializes_with_previous_frame() -> None:
    ds = synthetic_dataset(6, path_length=0.2)
    pipe, _ = build(ds, needs_pose=True)
    res = run_offline(pipe, ds.optical.frames)
    assert res[0].mode == "init" and res[1].mode == "keyframe"
    assert all(r.mode == "track" for r in res[2:])


def test_realtime_drops_what_it_cannot_keep_up_with() -> None:
    ds = synthetic_dataset(8, path_length=0.2)
    pipe, _ = build(ds)
    t = [0.0]

    def clock() -> float:  # every processed frame "costs" 0.25 s of a 0.1 s frame period
        return t[0]

    def sleep(dt: float) -> None:
        t[0] += dt

    step = pipe.step

    def slow_step(frame):
        t[0] += 0.25
        return step(frame)

    pipe.step = slow_step  # type: ignore[method-assign]
    res = run_realtime(pipe, ds.optical.frames, clock=clock, sleep=sleep)
    assert len(res) == 8
    assert sum(r.mode == "dropped" for r in res) >= 4
    assert res[0].mode == "keyframe"


def test_config_presets_and_validation(tmp_path) -> None:
    cfg = load_fusion_config()
    assert cfg.thresholds.tau_r < cfg.thresholds.tau_k
    rt = load_fusion_config("fusion_realtime_cpu")
    assert rt.matching.query_stride >= cfg.matching.query_stride
    bad = tmp_path / "bad.yaml"
    bad.write_text("thresholds: {tau_r: 0.5, tau_k: 0.3}\n")
    with pytest.raises(ConfigError, match="tau_r"):
        load_fusion_config(bad)
    bad.write_text("thresholds: {tau_x: 1}\n")
    with pytest.raises(ConfigError, match="tau_x"):
        load_fusion_config(bad)
    bad.write_text("thresholds: {tau_k: 0.3\nfoo: [1, 2\n")  # one line, not PyYAML's carets
    with pytest.raises(ConfigError, match=r"not valid YAML: line 2, column 4: expected") as e:
        load_fusion_config(bad)
    assert "\n" not in str(e.value)
    for sp in ("[2.0, 0.5]", "[-1.0, 2.0]", "[1.1, 2.0]"):  # s_p = 1 must stay admissible
        bad.write_text(f"scale: {{sp_range: {sp}}}\n")
        with pytest.raises(ConfigError, match="sp_range"):
            load_fusion_config(bad)
    child = tmp_path / "child.yaml"
    child.write_text("inherit: fusion_base.yaml\nseed: 3\n")
    (tmp_path / "fusion_base.yaml").write_text("thresholds: {tau_q: 2.5}\n")
    c = load_fusion_config(child)
    assert c.seed == 3 and c.thresholds.tau_q == 2.5
    # a user's file inherits a packaged preset by name, with or without ".yaml"
    stereo = load_fusion_config("fusion_stereo")
    for parent in ("fusion_stereo", "fusion_stereo.yaml"):
        mine = tmp_path / "mine.yaml"
        mine.write_text(f"inherit: {parent}\nkeyframes: {{export_conf: 2.0}}\n")
        m = load_fusion_config(mine)
        assert m.keyframes.export_conf == 2.0
        assert m.keyframes.depth_edge_rel == stereo.keyframes.depth_edge_rel is not None
    mine.write_text("inherit: fusion_stero\n")
    with pytest.raises(ConfigError, match="not found"):
        load_fusion_config(mine)
    assert isinstance(small_config(), FusionConfig)


def test_strided_acoustic_camera_sees_the_strided_pixels() -> None:
    pipe, ds = build(
        synthetic_dataset(3, path_length=0.1), small_config(scale={"acoustic_stride": 4})
    )
    full = pipe.camera.rays()
    sub = pipe.acoustic_camera.rays()
    assert torch.allclose(sub, full[2::4, 2::4], atol=1e-6)
    res = run_offline(pipe, ds.optical.frames)
    assert res[0].mode == "keyframe" and abs(res[1].s_m * pipe._last_s_m) > 0
    # strides that leave (almost) no pixel fail when the pipeline is built, not mid-run
    H, W = pipe.H, pipe.W
    with pytest.raises(ConfigError, match="query_stride"):
        build(ds, small_config(matching={"query_stride": 2 * max(H, W)}))
    with pytest.raises(ConfigError, match=r"acoustic_stride .* fewer than scale\.min_pixels"):
        build(ds, small_config(scale={"acoustic_stride": max(H, W)}))
    # a backend with a patch size (MASt3R: 16) refuses a rectify size that is no multiple
    from tests.doubles import AnalyticDepthDouble, GroundTruthPointmapDouble

    cfg = small_config()  # 96x72: 72 is no multiple of 16
    model = GroundTruthPointmapDouble(cfg.rectify.setup(ds.optical.camera).camera)
    model.size_multiple = 16
    with pytest.raises(ConfigError, match="needs multiples of 16"):
        cfg.setup(model, AnalyticDepthDouble(), ds.optical.camera)


def test_pose_needing_backend_skips_frames_without_parallax() -> None:
    ds = synthetic_dataset(8, path_length=0.28)  # 4 cm between frames
    cfg = small_config(keyframes={"track_min_baseline": 0.07})
    pipe, _ = build(ds, cfg, needs_pose=True)
    res = run_offline(pipe, ds.optical.frames)
    assert res[1].mode == "keyframe"
    ref = ds.optical.frames[1].pose[:3, 3]
    for r in res[2:]:
        if r.mode == "dropped":
            assert "track_min_baseline" in (r.note or "")
    assert np.linalg.norm(ds.optical.frames[2].pose[:3, 3] - ref) < 0.07
    assert res[2].mode == "dropped"
    assert any(r.mode in ("track", "keyframe") for r in res[3:])
    # a backend that needs no pose (MASt3R) ignores the setting
    pipe2, _ = build(ds, cfg, needs_pose=False)
    assert all(r.mode != "dropped" for r in run_offline(pipe2, ds.optical.frames))


def test_short_components_borrow_the_scale_of_the_long_ones() -> None:
    from sonar_mast3r.fusion import sim3

    ds = synthetic_dataset(44, path_length=1.9, haze_frames=(16, 26), seed=1)
    pipe, _ = build(ds, small_config(graph={"align_with_scale": True}))
    run_offline(pipe, ds.optical.frames)
    comps = pipe.graph.components()
    assert len(comps) >= 2
    ext = {}
    for c in comps:
        P = np.stack([pipe.map.keyframes[k].T_WC[:3, 3] for k in c])
        ext[c[0]] = 2 * np.linalg.norm(P - P.mean(0), axis=1).max()
    cut = float(np.median(list(ext.values())))
    pipe.config.graph.align_min_extent = cut + 1e-9
    pipe._realign()
    scale = {c: float(sim3.scale(pipe.map.alignment[c])) for c in ext}
    long = [c for c, e in ext.items() if e > cut]
    short = [c for c, e in ext.items() if e <= cut]
    assert long and short
    want = sum(scale[c] * ext[c] for c in long) / sum(ext[c] for c in long)
    for c in short:
        assert scale[c] == pytest.approx(want, rel=1e-9)
    # nothing long enough: every X is rigid
    pipe.config.graph.align_min_extent = 100.0
    pipe._realign()
    for c in ext:
        assert float(sim3.scale(pipe.map.alignment[c])) == pytest.approx(1.0, abs=1e-12)


def test_arm_world_poses_keep_the_arm_pose_and_the_graph_scale() -> None:
    from sonar_mast3r.fusion import sim3

    pipe, ds = build()
    run_offline(pipe, ds.optical.frames)
    aligned = {k.keyframe_id: pipe.world_pose(k.keyframe_id) for k in pipe.map.keyframes}
    pts_aligned = pipe.point_cloud()[0]
    pipe.config.graph.world_poses = "arm"
    for kf in pipe.map.keyframes:
        T = pipe.world_pose(kf.keyframe_id)
        M = sim3.matrix(T).cpu().numpy()
        s = float(sim3.scale(T))
        assert s == pytest.approx(float(sim3.scale(aligned[kf.keyframe_id])), rel=1e-12)
        np.testing.assert_allclose(M[:3, :3] / s, kf.T_WC[:3, :3], atol=1e-9)
        np.testing.assert_allclose(M[:3, 3], kf.T_WC[:3, 3], atol=1e-9)
    # the map follows the world poses, and they differ by no more than the arm's noise
    pts_arm = pipe.point_cloud()[0]
    assert pts_arm.shape == pts_aligned.shape
    assert 0 < float(np.median(np.linalg.norm(pts_arm - pts_aligned, axis=1))) < 0.02


def test_acoustic_keyframe_scale_anchors_every_keyframe_on_the_sonar() -> None:
    """keyframe_scale: acoustic starts each keyframe at s_m X_ff (no s_p chain); on the test
    double (random per-pair scale, undone by s_m) the map stays metric either way."""
    cfg = small_config()
    cfg.keyframes.keyframe_scale = "acoustic"
    pipe, ds = build(config=cfg)
    res = run_offline(pipe, ds.optical.frames)
    kfs = pipe.map.keyframes
    assert len(kfs) >= 2 and all(k.s_p == 1.0 for k in kfs)
    assert any(r.mode == "keyframe" and r.s_p not in (None, 1.0) for r in res[1:])  # s_p ran
    err = keyframe_errors(pipe, ds)
    assert np.all(np.abs(err["ratio"] - 1) < 0.02), err["ratio"]
    ref, _ = build()
    run_offline(ref, ds.optical.frames)
    assert any(k.s_p != 1.0 for k in ref.map.keyframes[1:])  # refined: the chain's s_p


class _BlindDepth:
    """Test double: the acoustic depth with no valid pixel for the calls in ``blind`` (the
    camera looking past the sonar's map), so those frames have no acoustic scale."""

    def __init__(self, inner, blind: set[int]) -> None:
        self.inner, self.blind, self.calls = inner, blind, 0

    def __call__(self, camera, T_WC):
        depth = self.inner(camera, T_WC)
        i, self.calls = self.calls, self.calls + 1
        return torch.full_like(depth, float("nan")) if i in self.blind else depth


@pytest.mark.parametrize("seed", [0, 1])
def test_frames_without_acoustic_scale_take_it_from_the_keyframe(seed) -> None:
    """A reused s_m belongs to another pair (the double draws each pair's scale at random):
    s_p against the metric keyframe must then carry the whole correction, beyond sp_range,
    and a frame that neither the sonar nor the keyframe scaled is not fused at all (only a
    recovery reference)."""
    blind = set(range(6, 12))
    pipe, ds = build(seed=seed)
    pipe.acoustic_depth = _BlindDepth(pipe.acoustic_depth, blind)
    res = run_offline(pipe, ds.optical.frames)
    lo, hi = pipe.config.scale.sp_range
    sp = [r.s_p for r in res if r.index in blind]
    assert all(r.note and "previous s_m" in r.note for r in res if r.index in blind)
    assert any(not lo <= v <= hi for v in sp), sp  # the double's scales need it
    err = keyframe_errors(pipe, ds)
    assert np.all(np.abs(err["ratio"] - 1) < 0.02), err["ratio"]

    cfg = small_config(scale={"min_matches": 10**7})  # no refinement: nothing verifies them
    pipe, ds = build(config=cfg, seed=seed)
    pipe.acoustic_depth = _BlindDepth(pipe.acoustic_depth, blind)
    res = run_offline(pipe, ds.optical.frames)
    # kept as recovery references (to match against), never fused nor keyframes
    assert all(r.mode == "recovery" and "not fused" in r.note for r in res if r.index in blind)
    assert all(k.frame_index not in blind for k in pipe.map.keyframes)
    after = [r for r in res if r.index > max(blind)]
    assert any(r.mode == "keyframe" for r in after)  # tracking resumes after the gap
    err = keyframe_errors(pipe, ds)
    assert np.all(np.abs(err["ratio"] - 1) < 0.02), err["ratio"]
    # a metric backend (scale 1 by construction) may reuse s_m: the frames are still fused
    pipe, ds = build(config=cfg, seed=seed)
    pipe.model.scale_range, pipe.model.metric = (1.0, 1.0), True
    pipe.acoustic_depth = _BlindDepth(pipe.acoustic_depth, blind)
    res = run_offline(pipe, ds.optical.frames)
    assert not any(r.note and "not fused" in r.note for r in res if r.index in blind)
    assert np.all(np.abs(keyframe_errors(pipe, ds)["ratio"] - 1) < 0.02)


def test_non_finite_backend_outputs_weigh_nothing() -> None:
    """A backend that returns NaN / inf for some pixels (e.g. a half-precision overflow):
    those pixels get zero confidence and a finite filler, so the map stays finite and
    metric, and finite predictions pass unchanged."""
    from sonar_mast3r.fusion.pipeline import finite_prediction

    pipe, ds = build()
    inner = pipe.model.predict_encoded

    def broken(enc_i, enc_j, T_ij=None, K=None):
        pred = inner(enc_i, enc_j, T_ij, K)
        pred.X_ii[:, :8, :12] = float("nan")  # a corner of points
        pred.C_j[:, -5:, :] = float("inf")  # a band of confidences
        pred.D_i[:, 20:24, 30:40, 0] = float("nan")  # a patch of descriptors
        return pred

    pipe.model.predict_encoded = broken
    res = run_offline(pipe, ds.optical.frames)
    assert len(pipe.map) >= 2 and res[0].mode == "keyframe"
    for kf in pipe.map.keyframes:
        assert torch.isfinite(kf.X).all() and torch.isfinite(kf.C).all()
    pts, _, _ = pipe.point_cloud()
    assert len(pts) > 1000 and np.isfinite(pts).all()
    assert np.all(np.abs(keyframe_errors(pipe, ds)["ratio"] - 1) < 0.02)

    pred = broken(pipe.map.keyframes[0].enc, pipe.map.keyframes[0].enc)[0]
    fixed = finite_prediction(pred)
    assert float(fixed.C_i[:8, :12].max()) == 0.0 and float(fixed.Q_i[20:24, 30:40].max()) == 0.0
    assert float(fixed.C_j[-5:].max()) == 0.0
    good = torch.ones_like(pred.C_i, dtype=torch.bool)
    good[:8, :12] = good[20:24, 30:40] = False
    assert torch.equal(fixed.C_i[good], pred.C_i[good])  # the rest untouched
    assert all(torch.isfinite(getattr(fixed, n)).all() for n in ("X_ii", "X_ji", "D_i", "C_j"))
    ok = inner(pipe.map.keyframes[0].enc, pipe.map.keyframes[0].enc)[0]
    assert finite_prediction(ok) is ok


def test_frames_with_an_invalid_timestamp_are_dropped_with_a_note() -> None:
    """A NaN or non-numeric timestamp would reach trajectory.tum (which the evaluator then
    refuses): such a frame is dropped like one with an invalid pose, and the run goes on."""
    import dataclasses

    pipe, ds = build()
    frames = list(ds.optical.frames)
    frames[3] = dataclasses.replace(frames[3], timestamp=float("nan"))
    frames[5] = dataclasses.replace(frames[5], timestamp="soon")
    res = run_offline(pipe, frames)
    assert res[3].mode == "dropped" and "invalid timestamp" in res[3].note
    assert res[5].mode == "dropped" and res[5].to_json()["timestamp"] is None
    assert len(pipe.map) >= 2 and all(np.isfinite(k.timestamp) for k in pipe.map.keyframes)
