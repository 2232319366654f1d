"""Sensor-to-world poses: validation and small rigid-transform helpers.

Convention (``docs/decisions.md``): a pose ``T_WS`` is a float64 4x4 matrix mapping points
from the sensor frame to the world frame, ``p_world = T_WS @ p_sensor``; translation in metres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sonar_mast3r.errors import PoseError

#: Tolerance on ``R^T R = I`` and ``det R = 1`` for a rotation read from a file.
ROTATION_TOL = 1e-4


def validate_pose(T: object, source: str | Path = "<pose>", what: str = "pose") -> np.ndarray:
    """Check that ``T`` is a finite rigid 4x4 transform and return it as float64 (4, 4).

    Raises :class:`PoseError` naming ``source`` and ``what`` (e.g. ``"pose 17"``) otherwise.
    """
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PoseError(source, f"{what} is not numeric: {exc}") from None
    if M.shape != (4, 4):
        raise PoseError(source, f"{what} has shape {M.shape}, expected (4, 4)")
    if not np.all(np.isfinite(M)):
        raise PoseError(source, f"{what} contains NaN or infinite values")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise PoseError(source, f"{what} last row is {M[3].tolist()}, expected [0, 0, 0, 1]")
    R = M[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ROTATION_TOL:
        raise PoseError(source, f"{what} rotation is not orthonormal (|R^T R - I| = {err:.2e})")
    det = np.linalg.det(R)
    if det < 0:
        raise PoseError(source, f"{what} rotation is a reflection (det = {det:.4f})")
    return M


def validate_poses(Ts: object, source: str | Path = "<poses>") -> np.ndarray:
    """Validate a stack of poses; returns float64 (N, 4, 4)."""
    arr = np.asarray(Ts, dtype=np.float64) if not isinstance(Ts, np.ndarray) else Ts
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise PoseError(source, f"poses have shape {arr.shape}, expected (N, 4, 4)")
    if len(arr) == 0:  # an empty pass (e.g. --max-frames 0) has no poses to check
        return np.zeros((0, 4, 4), dtype=np.float64)
    return np.stack([validate_pose(T, source, f"pose {i}") for i, T in enumerate(arr)])


def validate_timestamps(t: object, source: str | Path = "<timestamps>") -> np.ndarray:
    """Check timestamps are finite and strictly increasing; returns float64 (N,) seconds."""
    arr = np.asarray(t, dtype=np.float64)
    if arr.ndim != 1:
        raise PoseError(source, f"timestamps have shape {arr.shape}, expected (N,)")
    if not np.all(np.isfinite(arr)):
        raise PoseError(source, "timestamps contain NaN or infinite values")
    if arr.size > 1:
        bad = np.nonzero(np.diff(arr) <= 0)[0]
        if bad.size:
            i = int(bad[0])
            raise PoseError(
                source,
                f"timestamps are not strictly increasing: t[{i}]={arr[i]!r} >= "
                f"t[{i + 1}]={arr[i + 1]!r} ({bad.size} such steps)",
            )
    return arr


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack (..., 4, 4)) without a general matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_Wi: np.ndarray, T_Wj: np.ndarray) -> np.ndarray:
    """``T_ij = T_Wi^-1 T_Wj``: the pose of frame j expressed in frame i (``p_i = T_ij p_j``)."""
    return invert_pose(T_Wi) @ T_Wj


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points ``p`` of shape (..., 3)."""
    return p @ T[:3, :3].T + T[:3, 3]
