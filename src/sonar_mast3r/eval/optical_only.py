"""Optical-only baseline: MASt3R-SLAM behaviour (no sonar rescale, no arm poses).

What it does (spec-mast3r-slam §4, §6, §7, §8), built from the fusion package's own math
(:mod:`sonar_mast3r.fusion.matching`, :mod:`~sonar_mast3r.fusion.sim3`,
:class:`~sonar_mast3r.fusion.graph.FactorGraph`) and its typed config (thresholds τ_c, τ_q,
τ_k, τ_f, matching, graph and rectification parameters):

* the first keyframe sits at the identity; every later frame is tracked against the last
  keyframe by Sim(3) Gauss-Newton on the ray + distance residual of §6.2 (a two-node problem
  solved by the fusion factor graph with the keyframe held fixed), starting from the previous
  frame's pose; its canonical pointmap is fused into the keyframe;
* a new keyframe when ``min(α_match, α_unique) < τ_k``; tracking is lost when the match
  fraction falls below ``min_match_frac`` (MASt3R-SLAM: 0.05): the frame is skipped and the
  next one is tried against the last keyframe (a simplified relocalisation);
* after each new keyframe: an edge to the previous keyframe (and to the one before when its
  match fraction exceeds τ_f), Sim(3) Gauss-Newton over the graph;
* the map is the keyframes' canonical pointmaps placed by their Sim(3) poses: arbitrary frame
  and scale, so it is scored after a similarity alignment to the ground truth
  (``run.json``: ``"metric": false``).

Backends: MASt3R needs no pose. The classical stereo backend triangulates from a relative pose;
without the arm it gets the pose from the images (essential matrix on tracked corners,
OpenCV), with the translation scaled so that the pair's median depth is 1: an arbitrary
per-pair scale, like MASt3R's, that tracking must reconcile.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field

from sonar_mast3r.fusion import sim3
from sonar_mast3r.fusion.config import FusionConfig
from sonar_mast3r.fusion.graph import Factor, FactorGraph, GraphNode, GraphParams
from sonar_mast3r.fusion.matching import MatchingParams, match, stride_queries
from sonar_mast3r.fusion.pipeline import finite_prediction
from sonar_mast3r.io.atomic import write_json, write_text
from sonar_mast3r.io.camera import CameraFrame, CameraModel
from sonar_mast3r.models.base import EncodedImage, PointmapModel


class OpticalOnlyConfig(BaseModel):
    """Settings of the optical-only baseline (MASt3R-SLAM defaults where it has them)."""

    fusion: FusionConfig = Field(default_factory=FusionConfig)
    min_match_frac: float = Field(0.05, ge=0, le=1, description="tracking lost below this")
    tracking_iters: int = Field(20, gt=0, description="Gauss-Newton iterations per frame")
    frame_stride: int = Field(1, ge=1, description="process every k-th frame")
    min_parallax_px: float = Field(6.0, ge=0, description="stereo: least median flow to pair")
    essential_thresh_px: float = Field(1.0, gt=0, description="RANSAC threshold (pixels)")
    min_inliers: int = Field(40, gt=0, description="stereo: fewer essential inliers = lost")
    max_corners: int = Field(600, gt=0, description="corners tracked for the essential matrix")
    export_conf: float = Field(1.5, ge=0, description="map points need C̄ above this")


@dataclass(eq=False)
class _KF:
    index: int
    timestamp: float
    image: np.ndarray
    enc: EncodedImage
    X: torch.Tensor
    C: torch.Tensor
    N: int = 1

    @property
    def C_mean(self) -> torch.Tensor:
        return self.C / self.N


def essential_pose(
    img_i: np.ndarray, img_j: np.ndarray, K: np.ndarray, cfg: OpticalOnlyConfig
) -> np.ndarray | None:
    """Relative pose ``T_ij`` (pose of camera j in camera i, ``p_i = T_ij p_j``) from two
    rectified pinhole images, translation scaled so the median triangulated depth is 1.

    Returns None when there is too little texture or parallax (no reliable pose).
    """
    import cv2

    gi = cv2.cvtColor(img_i, cv2.COLOR_RGB2GRAY)
    gj = cv2.cvtColor(img_j, cv2.COLOR_RGB2GRAY)
    p_i = cv2.goodFeaturesToTrack(gi, cfg.max_corners, 0.01, 7)
    if p_i is None or len(p_i) < cfg.min_inliers:
        return None
    p_j, st, _ = cv2.calcOpticalFlowPyrLK(gi, gj, p_i, None, winSize=(21, 21), maxLevel=3)
    ok = st[:, 0] == 1
    p_i, p_j = p_i[ok, 0].astype(np.float64), p_j[ok, 0].astype(np.float64)
    if len(p_i) < cfg.min_inliers:
        return None
    if np.median(np.linalg.norm(p_j - p_i, axis=1)) < cfg.min_parallax_px:
        return None
    E, mask = cv2.findEssentialMat(
        p_i, p_j, K, method=cv2.RANSAC, prob=0.999, threshold=cfg.essential_thresh_px
    )
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, mask2, X = cv2.recoverPose(E, p_i, p_j, K, distanceThresh=1e3, mask=mask)
    good = mask2[:, 0] > 0
    if n < cfg.min_inliers or good.sum() < cfg.min_inliers:
        return None
    Xh = X[:, good]
    z = Xh[2] / Xh[3]
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) < cfg.min_inliers:
        return None
    # recoverPose: p_j = R p_i + t (unit t); depths z are in camera i
    T_ji = np.eye(4)
    T_ji[:3, :3], T_ji[:3, 3] = R, t[:, 0] / float(np.median(z))
    T_ij = np.linalg.inv(T_ji)
    return T_ij


class OpticalOnlySLAM:
    """Streaming optical-only reconstruction; :meth:`step` each frame, then :meth:`point_cloud`."""

    def __init__(
        self,
        config: OpticalOnlyConfig,
        model: PointmapModel,
        camera: CameraModel,
        device: str | torch.device = "cpu",
    ) -> None:
        self.cfg = config
        self.model = model
        self.device = torch.device(device)
        fc = config.fusion
        self.rectifier = fc.rectify.setup(camera)
        self.camera = self.rectifier.camera
        self.H, self.W = self.camera.height, self.camera.width
        self.K_np = self.camera.K
        self.K = torch.as_tensor(self.K_np, dtype=torch.float32, device=self.device)[None]
        m = fc.matching
        # MASt3R-SLAM matches raw pointmaps; with median-depth-1 pointmaps the 3-D gate is
        # relative to that unit, so its spec default (0.1) applies.
        self.mparams = MatchingParams(
            m.max_iter, m.lambda_init, m.convergence_thresh, 0.1, m.radius, m.dilation_max
        )
        self.q = stride_queries(self.H, self.W, m.query_stride, self.device)
        th, g = fc.thresholds, fc.graph
        self.gparams = GraphParams(
            max_iters=g.max_iters,
            delta_norm=g.delta_norm,
            sigma_ray=g.sigma_ray,
            sigma_dist=g.sigma_dist,
            huber=g.huber,
            Q_conf=th.tau_q,
            C_conf=th.tau_c,
        )
        self.track_params = GraphParams(
            max_iters=config.tracking_iters,
            delta_norm=1e-6,
            sigma_ray=g.sigma_ray,
            sigma_dist=g.sigma_dist,
            huber=g.huber,
            Q_conf=th.tau_q,
            C_conf=th.tau_c,
        )
        self.graph = FactorGraph(self.gparams)
        self.keyframes: list[_KF] = []
        self.poses: dict[int, torch.Tensor] = {}
        self.T_prev: torch.Tensor | None = None
        self.pending: tuple[CameraFrame, np.ndarray, EncodedImage] | None = None
        self.records: list[dict] = []

    # -------------------------------------------------------------- helpers
    def _tensor(self, img: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(img)).to(self.device)
        return (t.permute(2, 0, 1).float() / 255.0 - 0.5).div(0.5).unsqueeze(0)

    def _predict(self, img_i, enc_i, img_j, enc_j):
        """Pair (i, j) in frame i; None when a pose-needing backend gets no image-based pose."""
        T_ij = K = None
        if self.model.needs_pose:
            T = essential_pose(img_i, img_j, self.K_np, self.cfg)
            if T is None:
                return None
            T_ij = torch.as_tensor(T, dtype=torch.float32, device=self.device)[None]
            K = self.K
        with torch.inference_mode():
            pred = self.model.predict_encoded(enc_i, enc_j, T_ij, K)
        return finite_prediction(pred.to(self.device, torch.float32)[0])  # as the fusion does

    def _match(self, pred, C_ref_canon: torch.Tensor):
        """Keyframe-side queries of X_ji matched into X_ii (frame i = the query's partner)."""
        H, W = self.H, self.W
        res = match(
            pred.X_ii.view(1, H, W, 3),
            pred.X_ji.view(1, H, W, 3),
            pred.D_i.view(1, H, W, -1),
            pred.D_j.view(1, H, W, -1),
            query_idx=self.q,
            params=self.mparams,
        )
        idx, valid = res.idx[0], res.valid[0]
        Q = torch.sqrt((pred.Q_i.reshape(-1)[idx] * pred.Q_j.reshape(-1)[self.q]).clamp_min(0))
        th = self.cfg.fusion.thresholds
        ok = valid & (th.tau_q < Q) & (pred.C_i.reshape(-1)[idx] > th.tau_c)
        ok &= C_ref_canon[self.q] > th.tau_c
        n = self.q.numel()
        a_match = float(ok.sum()) / n
        a_unique = float(torch.unique(idx[valid]).numel()) / n
        return idx, valid, Q, a_match, a_unique

    def _record(self, frame: CameraFrame, mode: str, **kw) -> None:
        self.records.append(
            {"index": frame.index, "timestamp": float(frame.timestamp), "mode": mode, **kw}
        )

    # -------------------------------------------------------------- API
    def step(self, frame: CameraFrame) -> str:
        """Process one frame; returns its mode (init / track / keyframe / lost)."""
        img = self.rectifier.image(frame.image)
        enc = self.model.encode(self._tensor(img))
        if not self.keyframes:
            return self._init(frame, img, enc)
        return self._track(frame, img, enc)

    def _init(self, frame, img, enc) -> str:
        if self.model.needs_pose:
            if self.pending is None:
                self.pending = (frame, img, enc)
                self._record(frame, "init")
                return "init"
            f0, img0, enc0 = self.pending
            pred = self._predict(img0, enc0, img, enc)
            if pred is None:  # not enough parallax yet: keep the first frame, try the next
                self._record(frame, "init", note="no image-based pose yet")
                return "init"
        else:
            f0, img0, enc0 = frame, img, enc
            pred = self._predict(img, enc, img, enc)
        if not float(pred.C_i.max()) > self.cfg.fusion.thresholds.tau_i:
            self._record(frame, "init", note="low confidence")
            if self.model.needs_pose:
                self.pending = (frame, img, enc)
            return "init"
        kf = _KF(
            f0.index,
            float(f0.timestamp),
            img0,
            enc0,
            pred.X_ii.reshape(-1, 3).clone(),
            pred.C_i.reshape(-1).clone(),
        )
        self.keyframes.append(kf)
        self.graph.add_node(0)
        self.poses[0] = sim3.identity(dtype=torch.float64, device=self.device)
        self.T_prev = self.poses[0].clone()
        self._record(frame, "keyframe", keyframe_id=0)
        return "keyframe"

    def _track(self, frame, img, enc) -> str:
        kid = len(self.keyframes) - 1
        kf = self.keyframes[kid]
        pred = self._predict(img, enc, kf.image, kf.enc)
        if pred is None:
            self._record(frame, "lost", note="no image-based relative pose")
            return "lost"
        idx, valid, Q, a_match, a_unique = self._match(pred, kf.C_mean)
        if a_match < self.cfg.min_match_frac:
            self._record(frame, "lost", alpha_match=a_match)
            return "lost"
        X_f, C_f = pred.X_ii.reshape(-1, 3), pred.C_i.reshape(-1)
        # two-node problem: keyframe (id 0, fixed) and frame (id 1); factor ref f, query k
        poses = {
            0: self.poses[kid],
            1: (self.T_prev if self.T_prev is not None else self.poses[kid]).clone(),
        }
        nodes = {0: GraphNode(kf.X, kf.C_mean), 1: GraphNode(X_f, C_f)}
        g = FactorGraph(self.track_params)
        g.add_factor(Factor(1, 0, idx, self.q, valid, Q, a_match))
        rep = g.optimize(poses, nodes)
        T_Wf = poses[1]
        if not torch.isfinite(T_Wf).all() or rep.cholesky_failures >= self.cfg.tracking_iters:
            self._record(frame, "lost", note="tracking solve failed")
            return "lost"
        self.T_prev = T_Wf
        # fuse the keyframe's pixels as seen from f into its canonical pointmap (§2.2)
        T_kf = sim3.relative(self.poses[kid], T_Wf)
        X_in_k = sim3.act(T_kf.float(), pred.X_ji.reshape(-1, 3))
        C_new = pred.C_j.reshape(-1)
        ok = torch.isfinite(X_in_k).all(-1)
        C_new = torch.where(ok, C_new, torch.zeros_like(C_new))
        X_in_k = torch.where(ok.unsqueeze(-1), X_in_k, kf.X)
        Cs = (kf.C + C_new).clamp_min(1e-12)
        kf.X = (kf.C.unsqueeze(-1) * kf.X + C_new.unsqueeze(-1) * X_in_k) / Cs.unsqueeze(-1)
        kf.C, kf.N = kf.C + C_new, kf.N + 1
        if min(a_match, a_unique) >= self.cfg.fusion.thresholds.tau_k:
            self._record(frame, "track", alpha_match=a_match, alpha_unique=a_unique)
            return "track"
        new = _KF(frame.index, float(frame.timestamp), img, enc, X_f.clone(), C_f.clone())
        nid = len(self.keyframes)
        self.keyframes.append(new)
        self.poses[nid] = T_Wf.clone()
        self.graph.add_node(nid)
        self.graph.add_factor(Factor(nid, kid, idx, self.q, valid, Q, a_match))
        if nid >= 2:
            old = self.keyframes[nid - 2]
            p2 = self._predict(img, enc, old.image, old.enc)
            if p2 is not None:
                i2, v2, Q2, a2, _ = self._match(p2, old.C_mean)
                if a2 > self.cfg.fusion.thresholds.tau_f:
                    self.graph.add_factor(Factor(nid, nid - 2, i2, self.q, v2, Q2, a2))
        nodes_all = {k: GraphNode(K.X, K.C_mean) for k, K in enumerate(self.keyframes)}
        self.graph.optimize(self.poses, nodes_all, touching={nid})
        self.T_prev = self.poses[nid].clone()
        self._record(frame, "keyframe", keyframe_id=nid, alpha_match=a_match, alpha_unique=a_unique)
        return "keyframe"

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (M, 3) in the baseline's own (arbitrary) world frame and uint8 colours."""
        pts, cols = [], []
        for k, kf in enumerate(self.keyframes):
            m = (kf.C_mean > self.cfg.export_conf) & torch.isfinite(kf.X).all(-1)
            pts.append(sim3.act(self.poses[k].float(), kf.X[m]).cpu().numpy())
            cols.append(kf.image.reshape(-1, 3)[m.cpu().numpy()])
        if not pts:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        return np.concatenate(pts), np.concatenate(cols)

    def keyframe_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(timestamps (K,), rigid T_WC (K, 4, 4): rotation and centre of the Sim(3) poses)."""
        ts = np.array([kf.timestamp for kf in self.keyframes])
        T = np.tile(np.eye(4), (len(self.keyframes), 1, 1))
        for k in range(len(self.keyframes)):
            M = sim3.matrix(self.poses[k]).cpu().numpy()
            s = float(sim3.scale(self.poses[k]))
            T[k, :3, :3] = M[:3, :3] / s
            T[k, :3, 3] = M[:3, 3]
        return ts, T


def write_tum(path: str | Path, t: np.ndarray, T: np.ndarray) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines atomically."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.9f}" for v in (t[i], *T[i, :3, 3], *q[i])) for i in range(len(t))]
    write_text(path, "\n".join(lines) + "\n")


def optical_only(
    frames: list[CameraFrame],
    camera: CameraModel,
    model: PointmapModel,
    out_dir: str | Path,
    config: OpticalOnlyConfig | None = None,
    *,
    progress: bool = False,
    device: str | torch.device = "cpu",
) -> dict:
    """Run the optical-only baseline over ``frames`` and write a run directory:
    ``reconstruction.ply``, ``trajectory.tum``, ``frames.jsonl``, ``run.json``
    (``"metric": false``). Returns the run.json record."""
    from sonar_mast3r.eval.rundir import write_ply_points

    cfg = config or OpticalOnlyConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    slam = OpticalOnlySLAM(cfg, model, camera, device)
    todo = frames[:: cfg.frame_stride]
    if progress:
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task("optical-only baseline", total=len(todo))
            for f in todo:
                slam.step(f)
                bar.advance(task)
    else:
        for f in todo:
            slam.step(f)
    pts, cols = slam.point_cloud()
    produced = len(slam.keyframes) >= 2 and len(pts) > 0
    if produced:
        write_ply_points(out / "reconstruction.ply", pts, cols)
        t, T = slam.keyframe_trajectory()
        write_tum(out / "trajectory.tum", t, T)
    else:
        (out / "reconstruction.ply").unlink(missing_ok=True)
        (out / "trajectory.tum").unlink(missing_ok=True)
    write_text(out / "frames.jsonl", "".join(json.dumps(r) + "\n" for r in slam.records))
    modes: dict[str, int] = {}
    for r in slam.records:
        modes[r["mode"]] = modes.get(r["mode"], 0) + 1
    info = {
        "method": "optical-only",
        "metric": False,
        "description": "MASt3R-SLAM behaviour: ray-based Sim(3) tracking, no sonar, no arm poses",
        "backend": model.name,
        "produced": produced,
        "n_keyframes": len(slam.keyframes),
        "n_points": len(pts),
        "modes": modes,
        "frame_stride": cfg.frame_stride,
        "keyframe_scales": [float(sim3.scale(p)) for p in slam.poses.values()][:1000],
    }
    write_json(
        out / "run.json",
        {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in info.items()
        },
    )
    return info
