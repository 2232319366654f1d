"""Time sync and TF interpolation: SLERP, pose interpolation, TF trees, gaps, TUM files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.poses import invert_pose
from sonar_mast3r.io.sync import (
    SyncConfig,
    TransformBuffer,
    find_gaps,
    interpolate_poses,
    make_transform,
    matrix_to_quat,
    monotonic_mask,
    nearest_indices,
    quat_to_matrix,
    read_tum,
    slerp,
)


def _rand_quats(rng, n):
    return Rotation.random(n, random_state=rng).as_quat()


def test_quat_matrix_round_trip():
    q = _rand_quats(np.random.default_rng(0), 50)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    q2 = matrix_to_quat(R)
    # q and -q are the same rotation
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=1)), 1.0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), s=st.floats(0.0, 1.0))
def test_slerp_matches_scipy(seed, s):
    rng = np.random.default_rng(seed)
    q = _rand_quats(rng, 2)
    ours = slerp(q[:1], q[1:], np.array([s]))
    ref = Slerp([0.0, 1.0], Rotation.from_quat(q))([s]).as_quat()
    assert abs(abs(float(np.sum(ours * ref))) - 1.0) < 1e-9


def test_slerp_takes_the_short_arc():
    q0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    q1 = -Rotation.from_rotvec([0, 0, 0.2]).as_quat()[None]  # same rotation, opposite sign
    mid = slerp(q0, q1, np.array([0.5]))
    angle = Rotation.from_quat(mid).magnitude()[0]
    assert angle == pytest.approx(0.1, abs=1e-12)


def test_interpolate_exact_for_constant_rate_motion():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    t = np.linspace(0.0, 2.0, 11)
    q = Rotation.from_rotvec(axis[None] * 0.8 * t[:, None]).as_quat()
    x = np.stack([t, -2 * t, 0.5 + 0 * t], axis=1)
    query = np.array([0.0, 0.05, 0.77, 1.999, 2.0])
    T, ok = interpolate_poses(t, x, q, query)
    assert ok.all()
    expect = make_transform(
        np.stack([query, -2 * query, 0.5 + 0 * query], 1),
        Rotation.from_rotvec(axis[None] * 0.8 * query[:, None]).as_quat(),
    )
    np.testing.assert_allclose(T, expect, atol=1e-12)


def test_interpolate_never_extrapolates_and_respects_gaps():
    t = np.array([0.0, 1.0, 5.0, 6.0])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
    x = np.zeros((4, 3))
    query = np.array([-0.1, 0.0, 0.5, 3.0, 5.0, 6.0, 6.5, np.nan])
    T, ok = interpolate_poses(t, x, q, query, max_gap=2.0)
    assert ok.tolist() == [False, True, True, False, True, True, False, False]
    np.testing.assert_array_equal(T[~ok], np.broadcast_to(np.eye(4), (int((~ok).sum()), 4, 4)))
    _, ok = interpolate_poses(t, x, q, query)  # no gap limit: inside the span is fine
    assert ok.tolist() == [False, True, True, True, True, True, False, False]


def _buffer():
    rng = np.random.default_rng(3)
    buf = TransformBuffer(max_gap=0.5)
    times = np.linspace(10.0, 12.0, 21)
    qs = Rotation.from_rotvec(np.outer(times - 10.0, [0.1, 0.2, 0.3])).as_quat()
    for t, q in zip(times, qs, strict=True):
        buf.add("/world", "base", t, (t - 10.0, 0.0, 0.0), q)
    T_bs = make_transform(rng.normal(size=3), _rand_quats(rng, 1)[0])
    T_bc = make_transform(rng.normal(size=3), _rand_quats(rng, 1)[0])
    buf.add("base", "sonar", 0.0, T_bs[:3, 3], matrix_to_quat(T_bs[:3, :3]), static=True)
    buf.add("base", "cam", 0.0, T_bc[:3, 3], matrix_to_quat(T_bc[:3, :3]), static=True)
    return buf, T_bs, T_bc


def test_transform_buffer_composes_chains_and_inverse_edges():
    buf, T_bs, T_bc = _buffer()
    t = np.array([10.0, 10.55, 11.0, 12.0])
    T_wb, ok = buf.lookup("world", "base", t)
    assert ok.all()
    T_ws, ok = buf.lookup("world", "sonar", t)
    assert ok.all()
    np.testing.assert_allclose(T_ws, T_wb @ T_bs, atol=1e-12)
    # sonar -> cam walks up to the common parent and down again
    T_sc, ok = buf.lookup("sonar", "cam", t)
    np.testing.assert_allclose(
        T_sc, np.broadcast_to(invert_pose(T_bs) @ T_bc, (4, 4, 4)), atol=1e-12
    )
    # and a base that is not the root
    T_sw, _ = buf.lookup("sonar", "world", t)
    np.testing.assert_allclose(T_sw @ T_ws, np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)
    assert buf.root_of("cam") == "world"
    assert buf.time_span("sonar", "world") == (10.0, 12.0)


def test_transform_buffer_outside_span_is_invalid():
    buf, _, _ = _buffer()
    _, ok = buf.lookup("world", "sonar", np.array([9.0, 10.5, 12.5]))
    assert ok.tolist() == [False, True, False]
    _, ok = buf.lookup("sonar", "cam", np.array([0.0, 100.0]))  # static path: always valid
    assert ok.all()


def test_transform_buffer_errors():
    buf, _, _ = _buffer()
    with pytest.raises(RecordingError, match="no frame 'nope'"):
        buf.lookup("world", "nope", np.array([10.0]))
    buf.add("other_root", "island", 10.0, (0, 0, 0), (0, 0, 0, 1))
    with pytest.raises(RecordingError, match="not connected"):
        buf.lookup("world", "island", np.array([10.0]))
    bad = TransformBuffer()
    bad.add("a", "b", 0.0, (0, 0, 0), (0, 0, 0, 2.0))
    with pytest.raises(RecordingError, match="not unit length"):
        bad.finalize()
    with pytest.raises(RecordingError, match="invalid transform"):
        bad.add("a", "a", 0.0, (0, 0, 0), (0, 0, 0, 1))


def test_transform_buffer_sorts_dedups_and_counts():
    buf = TransformBuffer()
    for t in (2.0, 0.0, 1.0, 1.0):
        buf.add("w", "b", t, (t, 0, 0), (0, 0, 0, 1))
    buf.add("x", "b", 1.5, (0, 0, 0), (0, 0, 0, 1))  # second parent: ignored, reported
    buf.finalize()
    assert buf.stats.out_of_order == 1
    assert buf.stats.duplicates == 1
    assert buf.stats.reparented == ["b"]
    T, ok = buf.lookup("w", "b", np.array([0.5, 1.5]))
    assert ok.all()
    np.testing.assert_allclose(T[:, 0, 3], [0.5, 1.5])


def test_gaps_monotonic_nearest():
    t = np.array([0.0, 0.1, 0.2, 0.3, 1.0, 1.1, 1.2])
    gaps = find_gaps(t, "sonar", factor=3.0)
    assert [(g.start, g.end) for g in gaps] == [(0.3, 1.0)]
    assert gaps[0].duration == pytest.approx(0.7)
    assert monotonic_mask(np.array([0.0, 1.0, 0.5, 2.0, 2.0, np.nan, 3.0])).tolist() == [
        True,
        True,
        False,
        True,
        False,
        False,
        True,
    ]
    idx, ok = nearest_indices(np.array([0.0, 1.0, 2.0]), np.array([-0.2, 0.4, 0.6, 2.5]), 0.3)
    assert idx.tolist() == [0, 0, 1, 2]
    assert ok.tolist() == [True, False, False, False]


def test_sync_config_validates():
    assert SyncConfig().max_tf_gap == 1.0
    with pytest.raises(ValueError):
        SyncConfig(max_tf_gap=0.0)
    with pytest.raises(ValueError):
        SyncConfig(bogus=1)


def test_read_tum(tmp_path):
    p = tmp_path / "traj.tum"
    p.write_text("# t x y z qx qy qz qw\n2 1 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 3 0 0 0 0 0 1\n")
    t, x, _ = read_tum(p)
    assert t.tolist() == [1.0, 2.0]
    assert x[:, 0].tolist() == [0.0, 3.0]
    p.write_text("1 0 0 0 0 0 0\n")
    with pytest.raises(RecordingError, match=":1: expected 8 numbers"):
        read_tum(p)
    p.write_text("1 0 0 0 0 0 0 0\n")
    with pytest.raises(RecordingError, match="not unit length"):
        read_tum(p)
