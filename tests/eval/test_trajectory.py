from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sonar_mast3r.errors import DatasetError
from sonar_mast3r.eval.trajectory import (
    interpolate_poses,
    read_tum,
    trajectory_errors,
    umeyama,
)


def _traj(n=30, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)
    return T


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    R = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1, -2, 0.5])
    s1, _, _ = umeyama(src, dst, with_scale=False)
    assert s1 == 1.0


def test_ate_zero_after_sim3_and_nonzero_without():
    T_ref = _traj()
    S = np.eye(4)
    S[:3, :3] = 0.5 * Rotation.from_rotvec([0, 0, 0.7]).as_matrix()
    S[:3, 3] = [0.2, 0.1, -0.3]
    T_est = np.einsum("ij,njk->nik", S, T_ref)
    T_est[:, :3, :3] /= 0.5
    m, _ = trajectory_errors(T_est, T_ref, "sim3")
    assert m.ate_rmse < 1e-9 and m.scale == pytest.approx(2.0) and m.rot_rmse_deg < 1e-5
    assert m.rpe_trans_rmse < 1e-9
    m0, _ = trajectory_errors(T_est, T_ref, "none")
    assert m0.ate_rmse > 0.05


def test_ate_measures_known_noise():
    T_ref = _traj(400, 1)
    T_est = T_ref.copy()
    rng = np.random.default_rng(9)
    T_est[:, :3, 3] += rng.normal(0, 0.01, (400, 3))
    m, _ = trajectory_errors(T_est, T_ref, "se3")
    assert m.ate_rmse == pytest.approx(0.01 * np.sqrt(3), rel=0.1)


def test_tum_roundtrip_and_errors(tmp_path):
    T = _traj(5)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.9f}" for v in [i * 0.1, *T[i, :3, 3], *q[i]]) for i in range(5)]
    p = tmp_path / "trajectory.tum"
    p.write_text("\n".join(lines) + "\n")
    t, T2 = read_tum(p)
    assert np.allclose(t, np.arange(5) * 0.1) and np.allclose(T2, T, atol=1e-7)
    p.write_text("0 1 2 3 0 0 0 2\n")
    with pytest.raises(DatasetError, match="quaternion"):
        read_tum(p)
    p.write_text("0 1 2 3 nan\n")
    with pytest.raises(DatasetError, match="line 1"):
        read_tum(p)


def test_interpolation_midpoint():
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = [1, 0, 0]
    T[1, :3, :3] = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    out, valid = interpolate_poses(np.array([0.0, 1.0]), T, np.array([0.5, 2.0]))
    assert valid.tolist() == [True, False]
    assert np.allclose(out[0, :3, 3], [0.5, 0, 0])
    assert np.allclose(Rotation.from_matrix(out[0, :3, :3]).as_rotvec(), [0, 0, np.pi / 4])


def test_umeyama_returns_a_rotation_for_mirrored_points():
    """When the best orthogonal fit is a reflection (dst = src mirrored in z), Umeyama's sign
    correction still gives a proper rotation (det +1)."""
    rng = np.random.default_rng(4)
    src = rng.normal(size=(40, 3)) * [1.0, 0.6, 0.3]
    dst = src * [1.0, 1.0, -1.0]
    for with_scale in (True, False):
        _, R, _ = umeyama(src, dst, with_scale=with_scale)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_two_poses_are_translated_onto_the_reference():
    """Fewer than 3 poses: sim3/se3 alignment is a translation only, est + (mean ref - mean est)."""
    T_ref = _traj(2, 5)
    T_est = T_ref.copy()
    T_est[:, :3, 3] += [0.3, -0.2, 0.1]
    m, S = trajectory_errors(T_est, T_ref, "sim3")
    assert m.ate_rmse < 1e-12 and np.allclose(S[:3, 3], [-0.3, 0.2, -0.1])


def test_rotation_errors_of_one_turned_pose():
    """One pose of 10 turned by 2 deg about its z axis, no alignment: rotation ATE
    sqrt(2² / 10) deg; the two relative motions through it are off by 2 deg each, so the
    rotation RPE is sqrt(2 · 2² / 9) deg; positions are untouched."""
    T_ref = _traj(10, 6)
    T_est = T_ref.copy()
    T_est[4, :3, :3] = T_est[4, :3, :3] @ Rotation.from_rotvec([0, 0, np.radians(2)]).as_matrix()
    m, _ = trajectory_errors(T_est, T_ref, "none")
    assert m.ate_rmse == 0.0
    assert m.rot_rmse_deg == pytest.approx(np.sqrt(4 / 10), rel=1e-6)
    assert m.rpe_rot_rmse_deg == pytest.approx(np.sqrt(8 / 9), rel=1e-6)
