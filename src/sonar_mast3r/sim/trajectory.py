"""Rig, trajectories, timing and pose noise (spec sections 3.3 and 6).

Frames: world z up; wrist x forward, y right, z down; sonar = wrist axes (x boresight, y across
the fan, z across the elevation aperture); camera OpenCV. Poses are sensor-to-world 4x4.

A trajectory is a dense table of wrist poses over *nominal* time (the spec's durations); a pass
with fewer frames than the nominal 10 Hz count samples the same path faster (time compressed),
so a short test dataset still covers the whole sweep or tour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sonar_mast3r.sim.config import (
    ObjectCentricConfig,
    PoseConfig,
    PoseNoiseConfig,
    RigConfig,
    SweepConfig,
    TimingConfig,
)
from sonar_mast3r.sim.scene import Scene, stream

_TABLE_HZ = 100.0


def rpy_matrix(rpy_deg) -> np.ndarray:
    """R = Rz(yaw) Ry(-pitch) Rx(roll) in a z-down frame: positive pitch tilts x downwards."""
    r, p, y = (math.radians(a) for a in rpy_deg)
    return Rotation.from_euler("ZYX", [y, -p, r]).as_matrix()


def pose_matrix(cfg: PoseConfig, optical: bool = False) -> np.ndarray:
    """4x4 of a configured mount; ``optical`` applies the OpenCV permutation (z_c = forward,
    x_c = wrist y, y_c = wrist z) before the rotation."""
    T = np.eye(4)
    R = rpy_matrix(cfg.rpy_deg)
    if optical:
        R = R @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    T[:3, :3] = R
    T[:3, 3] = cfg.xyz
    return T


def rig_extrinsics(rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """True ``(T_wrist_sonar, T_wrist_camera)``."""
    return pose_matrix(rig.T_wrist_sonar), pose_matrix(rig.T_wrist_cam, optical=True)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(..., 6) [rotation vector (rad), translation (m)] -> (..., 4, 4) (rotation and
    translation applied independently, which is all a small perturbation needs)."""
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros((*xi.shape[:-1], 4, 4))
    out[..., :3, :3] = (
        Rotation.from_rotvec(xi[..., :3].reshape(-1, 3)).as_matrix().reshape(*xi.shape[:-1], 3, 3)
    )
    out[..., :3, 3] = xi[..., 3:]
    out[..., 3, 3] = 1.0
    return out


def perturb_extrinsic(T: np.ndarray, rig: RigConfig, rng: np.random.Generator) -> np.ndarray:
    """Calibration error (spec 3.3): the extrinsic handed to the pipeline."""
    xi = np.concatenate(
        [
            rng.normal(0, math.radians(rig.calib_perturb_rot_deg), 3),
            rng.normal(0, rig.calib_perturb_pos_m, 3),
        ]
    )
    return T @ se3_exp(xi)


def _frames(fwd: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) with x along ``fwd`` (N, 3) and y horizontal to the right."""
    fwd = fwd / np.linalg.norm(fwd, axis=-1, keepdims=True)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    return np.stack([fwd, right, down], -1)


@dataclass(eq=False)
class Trajectory:
    """Wrist poses ``T_W_wrist`` tabulated over nominal time ``tau`` (seconds)."""

    tau: np.ndarray
    poses: np.ndarray
    kind: str

    @property
    def duration(self) -> float:
        return float(self.tau[-1])

    def at(self, tau: np.ndarray) -> np.ndarray:
        """Interpolated wrist poses (N, 4, 4): linear position, slerp rotation."""
        tau = np.clip(np.asarray(tau, dtype=np.float64), self.tau[0], self.tau[-1])
        slerp = Slerp(self.tau, Rotation.from_matrix(self.poses[:, :3, :3]))
        out = np.zeros((len(tau), 4, 4))
        out[:, :3, :3] = slerp(tau).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(tau, self.tau, self.poses[:, k, 3])
        out[:, 3, 3] = 1.0
        return out


def sweep_trajectory(cfg: SweepConfig, T_wrist_sonar: np.ndarray) -> Trajectory:
    """Low-profile sonar sweep about a pivot (spec 6.2): yaw, tilt and lateral drift."""
    tau = np.arange(0.0, cfg.duration_s + 1e-9, 1.0 / _TABLE_HZ)
    yaw = np.radians(cfg.yaw_amp_deg) * np.sin(2 * np.pi * tau / cfg.yaw_period_s)
    tilt = np.radians(cfg.tilt_deg + cfg.tilt_amp_deg * np.sin(2 * np.pi * tau / cfg.tilt_period_s))
    drift = cfg.drift_amp_m * np.sin(2 * np.pi * tau / cfg.drift_period_s)
    fwd = np.stack([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), np.sin(tilt)], -1)
    R = _frames(fwd)  # R_W_sonar (N, 3, 3)
    R_w = R @ T_wrist_sonar[:3, :3].T
    p_s = np.asarray(cfg.pivot_m) + np.stack([0 * drift, drift, 0 * drift], -1)
    poses = np.zeros((len(tau), 4, 4))
    poses[:, :3, :3] = R_w
    poses[:, :3, 3] = p_s - R_w @ T_wrist_sonar[:3, 3]
    poses[:, 3, 3] = 1.0
    return Trajectory(tau, poses, "sweep")


def _camera_poses(o: np.ndarray, beta: np.ndarray, d: np.ndarray, off_vert: float) -> np.ndarray:
    """Camera poses (N, 4, 4) looking at ``o`` along azimuth ``beta`` from standoff ``d``."""
    a = np.stack(
        [
            np.cos(beta) * math.sin(off_vert),
            np.sin(beta) * math.sin(off_vert),
            np.full_like(beta, -math.cos(off_vert)),
        ],
        -1,
    )
    x_c = np.cross(a, np.array([0.0, 0.0, 1.0]))
    x_c /= np.linalg.norm(x_c, axis=-1, keepdims=True)
    y_c = np.cross(a, x_c)
    T = np.zeros((len(beta), 4, 4))
    T[:, :3, :3] = np.stack([x_c, y_c, a], -1)
    T[:, :3, 3] = o - d[:, None] * a
    T[:, 3, 3] = 1.0
    return T


def object_centric_trajectory(
    cfg: ObjectCentricConfig, scene: Scene, T_wrist_cam: np.ndarray
) -> Trajectory:
    """Approach every object from ``d_start`` to ``d_end`` with a small orbit, dwell, transit
    (spec 6.3); camera axis 30 deg off vertical, pointing away from the arm base."""
    objs = [o for o in scene.objects if cfg.objects is None or o.name in cfg.objects]
    if not objs:
        # no objects: look at the tank centre
        targets = [np.zeros(3)]
        tops = [0.0]
    else:
        base = np.asarray(cfg.arm_base_m)
        remaining = list(objs)
        order, cur = [], base[:2]
        while remaining:  # nearest-neighbour tour from the arm base
            k = int(np.argmin([np.linalg.norm(o.center[:2] - cur) for o in remaining]))
            order.append(remaining.pop(k))
            cur = order[-1].center[:2]
        targets = [o.center.copy() for o in order]
        # standoff is measured from the object's top (half its height along the tilted axis),
        # so the closest view of a tall object (crate, block) keeps d_end to its surface
        tops = [
            0.5 * float(o.extents[2]) / math.cos(math.radians(cfg.off_vertical_deg)) for o in order
        ]
    base = np.asarray(cfg.arm_base_m)
    off = math.radians(cfg.off_vertical_deg)
    T_cw = np.linalg.inv(T_wrist_cam)
    keys_t: list[np.ndarray] = []
    keys_T: list[np.ndarray] = []
    t = 0.0
    dt = 1.0 / _TABLE_HZ
    for o, top in zip(targets, tops, strict=True):
        beta0 = math.atan2(o[1] - base[1], o[0] - base[0])
        s = np.arange(round(cfg.approach_s / dt) + 1) * dt
        beta = beta0 + math.radians(cfg.orbit_deg) * np.sin(2 * np.pi * s / cfg.orbit_period_s)
        d = top + cfg.d_start + (cfg.d_end - cfg.d_start) * s / cfg.approach_s
        poses = _camera_poses(o, beta, d, off)
        if keys_T:  # transit from the last pose to this approach's start at transit_mps
            dist = np.linalg.norm(keys_T[-1][-1, :3, 3] - poses[0, :3, 3])
            t += max(dist / cfg.transit_mps, 1.0)
        keys_t.append(t + s)
        keys_T.append(poses)
        t += cfg.approach_s + cfg.dwell_s
        keys_t.append(np.array([t]))  # dwell: hold the closest pose
        keys_T.append(poses[-1:])
    cam = np.concatenate(keys_T)
    tau = np.concatenate(keys_t)
    keep = np.concatenate([[True], np.diff(tau) > 1e-9])
    return Trajectory(tau[keep], (cam @ T_cw)[keep], "object_centric")


@dataclass(eq=False)
class PassTiming:
    """Times of one pass: true capture ``t_true``, logged ``t_logged``, nominal ``tau_*``."""

    t_true: np.ndarray
    t_logged: np.ndarray
    tau_true: np.ndarray
    tau_logged: np.ndarray


def pass_timing(
    traj: Trajectory,
    n_frames: int,
    t0: float,
    latency: float,
    jitter: float,
    timing: TimingConfig,
    rng: np.random.Generator,
) -> PassTiming:
    """``n_frames`` at ``rate_hz`` starting at a random phase after ``t0``; the nominal path is
    time-scaled to fit. Logged = true + latency + jitter (kept strictly increasing).

    The pose error a logging delay causes is that of the arm moving at its *nominal* speed, so
    the delay is added in nominal path time, not scaled with the path: a short dataset that
    compresses a long path into few frames must not turn 60 ms of latency into metres of motion.
    """
    rate = timing.rate_hz
    period = 1.0 / rate
    phase = rng.uniform(0, period)
    t_true = t0 + phase + np.arange(n_frames) * period
    jit = np.clip(rng.normal(0, jitter, n_frames), -0.4 * period, 0.4 * period)
    t_logged = t_true + latency + jit
    span = max(n_frames - 1, 1) * period
    scale = traj.duration / span
    tau_true = (t_true - t_true[0]) * scale if n_frames else t_true
    tau_logged = tau_true + (t_logged - t_true) if n_frames else t_logged
    return PassTiming(t_true, t_logged, tau_true, tau_logged)


def pose_noise(t: np.ndarray, cfg: PoseNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """Right-multiplied SE(3) errors (N, 4, 4) of the measured wrist pose: white noise plus an
    Ornstein-Uhlenbeck drift (spec 6.5 fallback without an arm model)."""
    n = len(t)
    if not cfg.enabled or n == 0:
        return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    sig_w = np.r_[np.full(3, math.radians(cfg.white_rot_deg)), np.full(3, cfg.white_pos_m)]
    sig_o = np.r_[np.full(3, math.radians(cfg.ou_rot_deg)), np.full(3, cfg.ou_pos_m)]
    white = rng.normal(size=(n, 6)) * sig_w / math.sqrt(3)  # per-axis so the 3-D RMS = sigma
    ou = np.zeros((n, 6))
    ou[0] = rng.normal(size=6) * sig_o / math.sqrt(3)
    for k in range(1, n):  # a recursion over frames (not pixels)
        a = math.exp(-(t[k] - t[k - 1]) / cfg.ou_tau_s)
        ou[k] = a * ou[k - 1] + math.sqrt(1 - a * a) * rng.normal(size=6) * sig_o / math.sqrt(3)
    return se3_exp(white + ou)


def sensor_poses(
    traj: Trajectory,
    timing: PassTiming,
    T_wrist_sensor_true: np.ndarray,
    T_wrist_sensor_calib: np.ndarray,
    noise: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(true poses at capture, measured poses at the logged stamps), each (N, 4, 4)."""
    true = traj.at(timing.tau_true) @ T_wrist_sensor_true
    meas = traj.at(timing.tau_logged) @ noise @ T_wrist_sensor_calib
    return true, meas


def noise_stream(seed: int, name: str) -> np.random.Generator:
    return stream(seed, name)
