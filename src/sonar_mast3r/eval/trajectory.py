"""Trajectory errors: Umeyama alignment, ATE and RPE (spec-simulator §7.3).

Poses are sensor-to-world float64 (N, 4, 4). ``trajectory.tum`` lines are
``timestamp tx ty tz qx qy qz qw`` (TUM RGB-D format, Hamilton quaternion, x y z w).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sonar_mast3r.errors import DatasetError


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: returns (timestamps (N,), poses (N, 4, 4)).

    Comment lines (``#``) and blank lines are skipped. Raises :class:`DatasetError` on a
    malformed line or a non-unit quaternion.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "trajectory file not found")
    ts, poses = [], []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"not a text TUM trajectory: {exc}") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise DatasetError(path, f"line {lineno}: not numeric: {s[:60]!r}") from None
        if len(vals) != 8:
            raise DatasetError(path, f"line {lineno}: expected 8 numbers, got {len(vals)}")
        if not np.all(np.isfinite(vals)):
            raise DatasetError(path, f"line {lineno}: NaN or infinite value in {s[:60]!r}")
        q = np.array(vals[4:8])
        nq = np.linalg.norm(q)
        if abs(nq - 1.0) > 1e-3:
            raise DatasetError(path, f"line {lineno}: quaternion norm {nq:.4f} is not 1")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q / nq).as_matrix()
        T[:3, 3] = vals[1:4]
        ts.append(vals[0])
        poses.append(T)
    return np.array(ts, dtype=np.float64), (np.stack(poses) if poses else np.zeros((0, 4, 4)))


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991).

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 for a unique rotation.
        with_scale: False gives the rigid (SE(3)) fit with ``s = 1``.

    Returns:
        (s, R (3, 3), t (3,)).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 1:
        raise ValueError(f"umeyama needs two (N, 3) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = float(np.mean(np.sum(xs**2, axis=1)))
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 ``[[sR, t], [0, 1]]``."""
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return M


def interpolate_poses(
    t_ref: np.ndarray, T_ref: np.ndarray, t_query: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses at query times: linear in position, slerp in rotation.

    Returns (poses (M, 4, 4), valid (M,) bool: query time inside the reference span).
    """
    t_ref = np.asarray(t_ref, float)
    order = np.argsort(t_ref)
    t_ref, T_ref = t_ref[order], np.asarray(T_ref)[order]
    tq = np.asarray(t_query, float)
    valid = (tq >= t_ref[0]) & (tq <= t_ref[-1])
    tc = np.clip(tq, t_ref[0], t_ref[-1])
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    for k in range(3):
        out[:, k, 3] = np.interp(tc, t_ref, T_ref[:, k, 3])
    if len(t_ref) == 1:
        out[:, :3, :3] = T_ref[0, :3, :3]
    else:
        slerp = Slerp(t_ref, Rotation.from_matrix(T_ref[:, :3, :3]))
        out[:, :3, :3] = slerp(tc).as_matrix()
    return out, valid


@dataclass
class TrajectoryMetrics:
    """ATE / RPE of estimated poses against reference poses (metres, degrees)."""

    n_poses: int
    alignment: str
    """``"sim3"``, ``"se3"`` or ``"none"``."""
    scale: float
    """Scale of the alignment (1 for se3/none); ``scale - 1`` is the spec's scale error."""
    ate_rmse: float
    ate_mean: float
    ate_max: float
    rot_rmse_deg: float
    rpe_trans_rmse: float
    rpe_rot_rmse_deg: float
    """RPE between consecutive poses (after alignment)."""

    def to_dict(self) -> dict:
        return asdict(self)


def _rot_angle_deg(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def trajectory_errors(
    T_est: np.ndarray, T_ref: np.ndarray, alignment: str = "sim3"
) -> tuple[TrajectoryMetrics, np.ndarray]:
    """ATE/RPE of estimated poses (N, 4, 4) against reference poses (N, 4, 4) (same order).

    The estimate is aligned to the reference by Umeyama on camera positions (``"sim3"``,
    ``"se3"``) or left as is (``"none"``, for metric methods judged in the world frame).

    Returns (metrics, the 4x4 similarity applied to the estimate).
    """
    T_est = np.asarray(T_est, float)
    T_ref = np.asarray(T_ref, float)
    n = len(T_est)
    if n == 0 or T_est.shape != T_ref.shape:
        raise ValueError(f"pose stacks must match and be non-empty: {T_est.shape} vs {T_ref.shape}")
    p_est, p_ref = T_est[:, :3, 3], T_ref[:, :3, 3]
    if alignment == "none" or n < 3:
        s, R, t = 1.0, np.eye(3), np.zeros(3)
        if alignment != "none":  # too few poses for a rotation: translate only
            t = p_ref.mean(0) - p_est.mean(0)
    elif alignment in ("sim3", "se3"):
        s, R, t = umeyama(p_est, p_ref, with_scale=alignment == "sim3")
    else:
        raise ValueError(f"unknown alignment {alignment!r}")
    S = sim3_matrix(s, R, t)
    p_al = p_est @ (s * R).T + t
    R_al = R @ T_est[:, :3, :3]
    e = np.linalg.norm(p_al - p_ref, axis=1)
    rot_e = _rot_angle_deg(np.swapaxes(T_ref[:, :3, :3], -1, -2) @ R_al)
    if n >= 2:
        # relative motions in the aligned estimate vs the reference (translation scaled by s)
        d_est_R = np.swapaxes(R_al[:-1], -1, -2) @ R_al[1:]
        d_ref_R = np.swapaxes(T_ref[:-1, :3, :3], -1, -2) @ T_ref[1:, :3, :3]
        d_est_t = np.einsum("nji,nj->ni", R_al[:-1], p_al[1:] - p_al[:-1])
        d_ref_t = np.einsum("nji,nj->ni", T_ref[:-1, :3, :3], p_ref[1:] - p_ref[:-1])
        rpe_t = np.linalg.norm(d_est_t - d_ref_t, axis=1)
        rpe_r = _rot_angle_deg(np.swapaxes(d_ref_R, -1, -2) @ d_est_R)
        rpe_t_rmse = float(np.sqrt(np.mean(rpe_t**2)))
        rpe_r_rmse = float(np.sqrt(np.mean(rpe_r**2)))
    else:
        rpe_t_rmse = rpe_r_rmse = float("nan")
    m = TrajectoryMetrics(
        n,
        alignment,
        float(s),
        float(np.sqrt(np.mean(e**2))),
        float(e.mean()),
        float(e.max()),
        float(np.sqrt(np.mean(rot_e**2))),
        rpe_t_rmse,
        rpe_r_rmse,
    )
    return m, S
