"""The Sonar-MASt3R fusion pipeline: a streaming ``Pipeline.step(frame)`` and two runners.

Per camera frame f (paper, section "Real-time Opti-Acoustic Processing"):

1. rectify + resize the image to the network's pinhole camera (:mod:`sonar_mast3r.optical`);
2. predict the pair (f, reference) with the backend; the reference is the last keyframe, or in
   recovery mode the most confident of the recent frames;
3. render the acoustic depth ``D_A = F_D(K_i, T_Wf, V)`` and estimate ``s_m`` by RANSAC over Ω_D';
4. match the reference's pixels into f (projective matching, spec §5) on the metric pointmaps,
   keep Ω_M' (τ_c, τ_q), compute α_match, α_unique and the refinement ``s_p`` (arm pose T_kf);
5. fuse the reference keyframe's canonical pointmap, or start a new keyframe when
   ``min(α_match, α_unique) < τ_k``; enter recovery when ``α_match < τ_r``;
6. after a new keyframe: add graph edges (match fraction > τ_f), Gauss-Newton on the touched
   component, then the alignment ``X`` of that component to the arm poses.

Initialization (paper, "Initialization"): each frame is paired with itself until
``max(C_ii) > τ_i``. A backend that needs a baseline (``needs_pose``, e.g. the classical stereo
backend, which cannot triangulate a frame paired with itself) pairs the frame with the latest
earlier frame whose camera centre is at least ``init_min_baseline`` away (the oldest kept one
until the arm has moved that far), using the arm's relative pose.

Frames are camera-to-world poses from the arm (float64 4x4, OpenCV camera frame); pointmaps are
flattened row-major over the network image (``m = u + W v``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from sonar_mast3r.errors import ConfigError, PoseError, SonarMast3rError
from sonar_mast3r.fusion import sim3
from sonar_mast3r.fusion.config import FusionConfig
from sonar_mast3r.fusion.graph import Factor, FactorGraph, GraphNode, GraphParams, align_poses
from sonar_mast3r.fusion.keyframes import FrameState, KeyframeMap
from sonar_mast3r.fusion.matching import MatchingParams, match, stride_queries
from sonar_mast3r.fusion.refine import (
    DepthRefineConfig,
    KeyframeDepths,
    RefineResult,
    apply_distortion,
    fit_distortions,
)
from sonar_mast3r.fusion.scale import ransac_scale, refine_scale
from sonar_mast3r.fusion.visibility import depth_edges, seen_through
from sonar_mast3r.io.camera import CameraFrame, CameraModel, PinholeCamera
from sonar_mast3r.io.poses import invert_pose, validate_pose
from sonar_mast3r.models.base import EncodedImage, PairPrediction, PointmapModel
from sonar_mast3r.optical.color import correct_colors
from sonar_mast3r.runtime import resolve_device

#: ``F_D(K_i, T_Wf, V)``: (pinhole camera, camera-to-world pose) -> (H, W) float32 ray-length
#: depth in metres, NaN where no occupied voxel is hit.
AcousticDepth = Callable[[PinholeCamera, np.ndarray], torch.Tensor]

STAGES = ("rectify", "encode", "acoustic", "predict", "scale", "match", "fuse", "graph", "total")


def finite_prediction(pred: PairPrediction) -> PairPrediction:
    """``pred`` (one pair, unbatched) with every non-finite output made harmless.

    A pixel whose point, confidence, descriptor or descriptor confidence is NaN or infinite
    (e.g. a half-precision overflow) gets confidence 0 and descriptor confidence 0, below
    every gate (Ω_D', Ω_M', export, the graph), so it weighs nothing in a keyframe average;
    its point becomes the median of the finite points, its descriptor zeros, so that no NaN
    reaches the matching or the map. Finite predictions are returned unchanged.
    """
    sides = []
    changed = False
    for X, C, D, Q in (
        (pred.X_ii, pred.C_i, pred.D_i, pred.Q_i),
        (pred.X_ji, pred.C_j, pred.D_j, pred.Q_j),
    ):
        ok_x = torch.isfinite(X).all(-1)
        ok = ok_x & torch.isfinite(C) & torch.isfinite(D).all(-1) & torch.isfinite(Q)
        if bool(ok.all()):
            sides.append((X, C, D, Q))
            continue
        changed = True
        fill = X[ok_x].median(0).values if bool(ok_x.any()) else X.new_tensor([0.0, 0.0, 1.0])
        bad = ~ok
        sides.append(
            (
                torch.where(bad[..., None], fill, X),
                torch.where(bad, torch.zeros_like(C), C),
                torch.where(bad[..., None], torch.zeros_like(D), D),
                torch.where(bad, torch.zeros_like(Q), Q),
            )
        )
    if not changed:
        return pred
    (X_ii, C_i, D_i, Q_i), (X_ji, C_j, D_j, Q_j) = sides
    return PairPrediction(X_ii, X_ji, C_i, C_j, D_i, D_j, Q_i, Q_j)


class GridDepth:
    """``F_D`` from an acoustic occupancy grid.

    ``surface="occupancy"``: the paper's first occupied voxel along each ray
    (``acoustic.render.DepthRenderer``); ``surface="ratio"``: the first crossing of ``level`` in
    the trilinear occupancy-ratio field (``acoustic.surface``), less biased towards the camera.
    A grid without observation counts (e.g. ground-truth occupancy) always uses ``occupancy``.
    The renderer is built once per camera model and reused for every pose.
    """

    def __init__(
        self,
        grid: Any,
        *,
        subvoxel: bool = False,
        max_range: float | None = None,
        surface: str = "occupancy",
        level: float = 0.95,
        device: str | torch.device = "cpu",
    ) -> None:
        if surface not in ("occupancy", "ratio"):
            raise ValueError(f"surface must be 'occupancy' or 'ratio', got {surface!r}")
        counts = grid.obs_count is not None and grid.occ_count is not None
        if surface == "ratio" and not (counts and np.asarray(grid.obs_count).any()):
            surface = "occupancy"
        self.grid = grid
        self.subvoxel = subvoxel
        self.max_range = max_range
        self.surface = surface
        self.level = level
        self.device = device
        self._renderer: Any = None

    @classmethod
    def from_config(cls, grid: Any, scale: Any, device: str | torch.device = "cpu") -> GridDepth:
        """From a :class:`~sonar_mast3r.fusion.config.ScaleConfig` (``acoustic_surface`` etc.)."""
        return cls(
            grid,
            subvoxel=scale.subvoxel,
            max_range=scale.max_range,
            surface=scale.acoustic_surface,
            level=scale.ratio_level,
            device=device,
        )

    def __call__(self, camera: PinholeCamera, T_WC: np.ndarray) -> torch.Tensor:
        if self._renderer is None or self._renderer.camera != camera:
            if self.surface == "ratio":
                from sonar_mast3r.acoustic.surface import RatioSurfaceRenderer

                self._renderer = RatioSurfaceRenderer(
                    self.grid, camera, level=self.level, device=self.device
                )
            else:
                from sonar_mast3r.acoustic.render import DepthRenderer

                self._renderer = DepthRenderer(self.grid, camera, device=self.device)
        if self.surface == "ratio":
            return self._renderer.render(T_WC, max_range=self.max_range)
        return self._renderer.render(
            T_WC, subvoxel=self.subvoxel, z_depth=False, max_range=self.max_range
        )


class PipelineObserver(Protocol):
    """Receives the pipeline's intermediate products (e.g. the rerun viewer)."""

    def on_frame(self, pipeline: Pipeline, frame: CameraFrame, info: StepInfo) -> None: ...

    def on_map(self, pipeline: Pipeline) -> None: ...


@dataclass
class FrameResult:
    """One line of ``frames.jsonl``."""

    index: int
    timestamp: float
    mode: str
    """``init``, ``track``, ``keyframe``, ``recovery`` or ``dropped``."""
    alpha_match: float | None = None
    alpha_unique: float | None = None
    s_m: float | None = None
    s_p: float | None = None
    inlier_ratio: float | None = None
    keyframe_id: int | None = None
    reference: int | None = None
    """Frame index of the reference the frame was matched against."""
    ms: dict[str, float] = field(default_factory=dict)
    cpu_ms: dict[str, float] = field(default_factory=dict)
    """CPU time of this process per stage (all threads); on a shared machine wall time
    overstates the cost, CPU time does not."""
    note: str | None = None

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


@dataclass
class StepInfo:
    """Intermediate products of one step, for observers (viewer) and tests."""

    image: np.ndarray
    D_A: torch.Tensor | None = None
    X_f: torch.Tensor | None = None
    C_f: torch.Tensor | None = None
    matches_ref: torch.Tensor | None = None
    """(M,) reference pixel indices of the Ω_M' matches."""
    matches_frame: torch.Tensor | None = None
    """(M,) frame pixel indices of the Ω_M' matches."""
    reference_image: np.ndarray | None = None


class _Timer:
    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.ms: dict[str, float] = {}
        self.cpu_ms: dict[str, float] = {}
        self._t = 0.0
        self._c = 0.0

    def start(self) -> None:
        self._t = time.perf_counter()
        self._c = time.process_time()

    def lap(self, name: str) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now, cpu = time.perf_counter(), time.process_time()
        self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (now - self._t)
        self.cpu_ms[name] = self.cpu_ms.get(name, 0.0) + 1e3 * (cpu - self._c)
        self._t, self._c = now, cpu


def _seconds(t: Any) -> float:
    """A timestamp as float seconds; NaN (written as null) when it is not a number."""
    try:
        return float(t)
    except (TypeError, ValueError):
        return math.nan


def _check_strides(config: FusionConfig, H: int, W: int, n: int) -> None:
    """Strides that leave too few pixels of an (H, W) camera fail here, not mid-run; ``n``:
    the acoustic pixels the ``scale.acoustic_stride`` leaves."""
    st = config.matching.query_stride
    if st // 2 >= min(H, W):
        raise ConfigError(f"matching.query_stride {st} leaves no query pixel in a {W}x{H} image")
    if n < config.scale.min_pixels:
        raise ConfigError(
            f"scale.acoustic_stride {config.scale.acoustic_stride} leaves {n} acoustic pixels "
            f"of a {W}x{H} image, fewer than scale.min_pixels ({config.scale.min_pixels}): "
            "s_m could never be fitted"
        )


class Pipeline:
    """Streaming Sonar-MASt3R: call :meth:`step` with each camera frame, in time order."""

    def __init__(
        self,
        config: FusionConfig,
        model: PointmapModel,
        acoustic_depth: AcousticDepth,
        camera: CameraModel,
        *,
        device: str | torch.device | None = None,
        observer: PipelineObserver | None = None,
    ) -> None:
        self.config = config
        self.model = model
        self.acoustic_depth = acoustic_depth
        self.device = resolve_device(device if device is not None else model.device)
        self.rectifier = config.rectify.setup(camera)
        self.camera: PinholeCamera = self.rectifier.camera
        self.H, self.W = self.camera.height, self.camera.width
        self.K = torch.as_tensor(self.camera.K, dtype=torch.float32, device=self.device)[None]
        # D_A only feeds the one-number fit s_m: a strided pixel grid is enough (and cheaper).
        st = config.scale.acoustic_stride
        self._a_off = st // 2
        c = self.camera
        aw, ah = len(range(self._a_off, self.W, st)), len(range(self._a_off, self.H, st))
        _check_strides(config, self.H, self.W, aw * ah)
        self.acoustic_camera = PinholeCamera(
            aw,
            ah,
            c.fx / st,
            c.fy / st,
            (c.cx - self._a_off) / st,
            (c.cy - self._a_off) / st,
        )
        m = model.size_multiple
        if self.W % m or self.H % m:
            raise ConfigError(
                f"rectify size {self.W}x{self.H}: the {model.name} backend needs multiples of {m}"
            )
        th = config.thresholds
        g = config.graph
        self.graph = FactorGraph(
            GraphParams(
                max_iters=g.max_iters,
                delta_norm=g.delta_norm,
                sigma_ray=g.sigma_ray,
                sigma_dist=g.sigma_dist,
                huber=g.huber,
                Q_conf=th.tau_q,
                C_conf=th.tau_c,
                block_dtype=g.block_dtype,
            )
        )
        m = config.matching
        self.match_params = MatchingParams(
            m.max_iter,
            m.lambda_init,
            m.convergence_thresh,
            m.dist_thresh,
            m.radius,
            m.dilation_max,
            jacobian=m.jacobian,
            freeze_step=m.freeze_step,
        )
        self.query_idx = stride_queries(self.H, self.W, m.query_stride, self.device)
        self.map = KeyframeMap()
        self.mode = "init"
        self.recent: deque[FrameState] = deque(maxlen=config.keyframes.recovery_window)
        self._init_frames: deque[FrameState] = deque(maxlen=config.keyframes.init_history)
        self._warm: tuple[int, torch.Tensor] | None = None
        self._last_s_m: float | None = None
        self._gen = torch.Generator().manual_seed(config.seed)
        self.results: list[FrameResult] = []
        self.observer = observer
        self.solve_reports: list[Any] = []
        self._colors: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ helpers
    def _to_tensor(self, img: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(img)).to(self.device)
        return (t.permute(2, 0, 1).float() / 255.0 - 0.5).div(0.5).unsqueeze(0)

    def _predict(
        self, enc_i: EncodedImage, enc_j: EncodedImage, T_Wi: np.ndarray, T_Wj: np.ndarray
    ) -> PairPrediction:
        T_ij = K = None
        if self.model.needs_pose:
            T_ij = torch.as_tensor(
                invert_pose(T_Wi) @ T_Wj, dtype=torch.float32, device=self.device
            )[None]
            K = self.K
        with torch.inference_mode():
            pred = self.model.predict_encoded(enc_i, enc_j, T_ij, K)
        return finite_prediction(pred.to(self.device, torch.float32)[0])

    def _scale(self, X_ii: torch.Tensor, C_ii: torch.Tensor, D_A: torch.Tensor):
        s = self.config.scale
        o, st = self._a_off, s.acoustic_stride
        X_ii, C_ii = X_ii[o::st, o::st], C_ii[o::st, o::st]
        D_O = X_ii.norm(dim=-1)
        est = ransac_scale(
            D_O,
            D_A.to(D_O.device),
            C_ii,
            rel_thresh=s.ransac_rel_thresh,
            iterations=s.ransac_iterations,
            max_eval=s.ransac_max_eval,
            min_pixels=s.min_pixels,
            generator=self._gen,
        )
        ok = est.valid and est.inlier_ratio >= s.min_inlier_ratio
        return est, ok

    def _reference(self) -> FrameState:
        if self.mode == "recovery" and self.recent:
            return max(self.recent, key=lambda f: f.mean_confidence)
        return self.map.last  # type: ignore[return-value]

    def _match(
        self,
        X_i: torch.Tensor,
        X_ji: torch.Tensor,
        D_i: torch.Tensor,
        D_j: torch.Tensor,
        Q_i: torch.Tensor,
        Q_j: torch.Tensor,
        C_i: torch.Tensor,
        C_j_canon: torch.Tensor,
        warm: torch.Tensor | None = None,
    ):
        """Match pixels of j (queries, strided) into i; returns idx, valid, Q, Ω_M', α's."""
        q = self.query_idx
        H, W = self.H, self.W
        res = match(
            X_i.view(1, H, W, 3),
            X_ji.view(1, H, W, 3),
            D_i.view(1, H, W, -1),
            D_j.view(1, H, W, -1),
            idx_init=warm,
            query_idx=q,
            params=self.match_params,
        )
        idx, valid = res.idx[0], res.valid[0]
        Q = torch.sqrt((Q_i.reshape(-1)[idx] * Q_j.reshape(-1)[q]).clamp_min(0))
        th = self.config.thresholds
        omega = (
            valid & (C_j_canon[q] > th.tau_c) & (C_i.reshape(-1)[idx] > th.tau_c) & (th.tau_q < Q)
        )
        nq = q.numel()
        a_match = float(omega.sum()) / nq
        a_unique = float(torch.unique(idx[valid]).numel()) / nq
        return idx, valid, Q, omega, a_match, a_unique

    # ------------------------------------------------------------------ API
    def drop(self, frame: CameraFrame, note: str = "real time: not processed") -> FrameResult:
        """Record a frame that was not processed (real-time mode falls behind)."""
        r = FrameResult(frame.index, _seconds(frame.timestamp), "dropped", note=note)
        self.results.append(r)
        return r

    def step(self, frame: CameraFrame) -> FrameResult:
        """Process one camera frame (measured pose in ``frame.pose``) and return its record."""
        timer = _Timer(self.device)
        timer.start()
        t_all, c_all = time.perf_counter(), time.process_time()
        try:
            T_Wf = validate_pose(frame.pose, f"frame {frame.index}", "camera pose")
        except PoseError as exc:
            return self.drop(frame, f"invalid pose: {exc.problem}")
        if not math.isfinite(_seconds(frame.timestamp)):  # the trajectory is keyed by it
            return self.drop(frame, f"invalid timestamp {frame.timestamp!r}")
        ref = None if self.mode == "init" else self._reference()
        if ref is not None and self.model.needs_pose:
            skip = self._short_baseline(T_Wf, ref)
            if skip is not None:
                return self.drop(frame, skip)
        img = self.rectifier.image(frame.image)
        x = self._to_tensor(img)
        timer.lap("rectify")
        enc = self.model.encode(x)
        timer.lap("encode")
        D_A = self.acoustic_depth(self.acoustic_camera, T_Wf).to(self.device, torch.float32)
        timer.lap("acoustic")
        info = StepInfo(image=img, D_A=D_A)
        if self.mode == "init":
            res = self._step_init(frame, T_Wf, img, enc, D_A, timer, info)
        else:
            res = self._step_track(frame, T_Wf, img, enc, D_A, timer, info, ref)
        res.ms = {k: round(v, 3) for k, v in timer.ms.items()}
        res.ms["total"] = round(1e3 * (time.perf_counter() - t_all), 3)
        res.cpu_ms = {k: round(v, 3) for k, v in timer.cpu_ms.items()}
        res.cpu_ms["total"] = round(1e3 * (time.process_time() - c_all), 3)
        self.results.append(res)
        if self.observer is not None:
            self.observer.on_frame(self, frame, info)
            if res.mode == "keyframe":
                self.observer.on_map(self)
        return res

    def _short_baseline(self, T_Wf: np.ndarray, ref: FrameState) -> str | None:
        """Why a pose-triangulating backend should skip this frame against ``ref`` (None:
        process it).

        Right after a keyframe the arm has moved millimetres: such a backend gets no parallax,
        its confidences collapse to C = 1, the match fraction to 0, and the frame would push the
        pipeline into recovery for no optical reason.
        """
        need = self.config.keyframes.track_min_baseline
        if need <= 0:
            return None
        b = float(np.linalg.norm(ref.T_WC[:3, 3] - T_Wf[:3, 3]))
        if b >= need:
            return None
        return (
            f"baseline {1e3 * b:.0f} mm to frame {ref.frame_index} < track_min_baseline "
            f"{1e3 * need:.0f} mm: nothing to triangulate"
        )

    # ------------------------------------------------------------------ modes
    def _init_partner(self, T_Wf: np.ndarray) -> FrameState | None:
        """The latest earlier init frame at least ``init_min_baseline`` from ``T_Wf`` (else the
        oldest kept one, the widest baseline available so far)."""
        if not self._init_frames:
            return None
        need = self.config.keyframes.init_min_baseline
        for s in reversed(self._init_frames):
            if np.linalg.norm(s.T_WC[:3, 3] - T_Wf[:3, 3]) >= need:
                return s
        return self._init_frames[0]

    def _step_init(self, frame, T_Wf, img, enc, D_A, timer, info) -> FrameResult:
        th = self.config.thresholds
        state = FrameState(
            frame.index, float(frame.timestamp), T_Wf, img, enc, torch.zeros(0, 3), torch.zeros(0)
        )
        if self.model.needs_pose:
            prev = self._init_partner(T_Wf)
            self._init_frames.append(state)
            if prev is None:
                return FrameResult(
                    frame.index,
                    float(frame.timestamp),
                    "init",
                    note="waiting for a second frame (backend needs a baseline)",
                )
            pred = self._predict(enc, prev.enc, T_Wf, prev.T_WC)
        else:
            pred = self._predict(enc, enc, T_Wf, T_Wf)
        timer.lap("predict")
        X, C = pred.X_ii, pred.C_i
        c_max = float(C.max())
        r = FrameResult(frame.index, float(frame.timestamp), "init")
        if not c_max > th.tau_i:
            r.note = f"max(C_ii) = {c_max:.2f} <= tau_i"
            return r
        est, ok = self._scale(X, C, D_A)
        timer.lap("scale")
        r.s_m, r.inlier_ratio = est.scale, est.inlier_ratio
        if not ok:
            r.note = f"no acoustic scale ({est.n_pixels} pixels in Omega_D')"
            return r
        self._last_s_m = est.scale
        state.X = (est.scale * X).reshape(-1, 3)
        state.C = C.reshape(-1).clone()
        state.s_m, state.s_p = est.scale, 1.0
        info.X_f, info.C_f = state.X, state.C
        self._add_keyframe(state, D_A, None, timer)
        self._init_frames.clear()  # their encodings are not needed any more
        self.mode = "track"
        r.mode, r.keyframe_id, r.s_p = "keyframe", state.keyframe_id, 1.0
        return r

    def _step_track(self, frame, T_Wf, img, enc, D_A, timer, info, ref) -> FrameResult:
        th = self.config.thresholds
        pred = self._predict(enc, ref.enc, T_Wf, ref.T_WC)
        timer.lap("predict")
        est, ok = self._scale(pred.X_ii, pred.C_i, D_A)
        r = FrameResult(
            frame.index,
            float(frame.timestamp),
            "track",
            reference=ref.frame_index,
            inlier_ratio=est.inlier_ratio,
        )
        if ok:
            s_m = est.scale
            self._last_s_m = s_m
        else:
            s_m = self._last_s_m if self._last_s_m is not None else 1.0
            r.note = "no acoustic scale: previous s_m reused"
        r.s_m = s_m
        timer.lap("scale")
        X_ff = (s_m * pred.X_ii).reshape(-1, 3)
        X_kf = (s_m * pred.X_ji).reshape(-1, 3)
        C_ff, C_kf = pred.C_i.reshape(-1), pred.C_j.reshape(-1)
        warm = None
        if self._warm is not None and self._warm[0] == ref.frame_index:
            warm = self._warm[1][None]
        idx, valid, Q, omega, a_match, a_unique = self._match(
            X_ff, X_kf, pred.D_i, pred.D_j, pred.Q_i, pred.Q_j, C_ff, ref.C_mean, warm
        )
        self._warm = (ref.frame_index, idx)
        r.alpha_match, r.alpha_unique = a_match, a_unique
        q = self.query_idx
        T_kf = invert_pose(ref.T_WC) @ T_Wf
        scale_known = ok or self.model.metric
        s_p, refined = 1.0, False
        n_omega = int(omega.sum())
        sc = self.config.scale
        # a recovery reference whose own scale was never verified cannot verify this one
        if n_omega >= sc.min_matches and ref.scale_verified:
            cand = refine_scale(
                ref.X[q][omega].double(),
                X_ff[idx][omega].double(),
                torch.as_tensor(T_kf, device=self.device),
                mode=sc.refine_mode,
                estimator=sc.refine_estimator,
            )
            # A reused s_m belongs to another pair: unless the backend is metric, s_p then
            # carries the whole correction, and sp_range (meant for a verified s_m) is moot.
            admissible = sc.sp_range[0] <= cand <= sc.sp_range[1] if scale_known else cand > 0
            if math.isfinite(cand) and admissible:
                s_p, refined = cand, True
        r.s_p = s_p
        s = s_p  # X_ff, X_kf already carry s_m
        timer.lap("match")
        # Neither the sonar nor the keyframe verified an unverified pair's scale: it is not
        # fused and starts no keyframe (its scale is another pair's), but it stays a recovery
        # reference to match against, or recovery would only have stale ones.
        verified = scale_known or refined
        info.X_f, info.C_f = s * X_ff, C_ff
        info.matches_ref, info.matches_frame = q[omega], idx[omega]
        info.reference_image = ref.image
        # The frame's own pointmap, as it would start a keyframe: refined to the reference's
        # scale (a chain), or the acoustic scale alone (keyframes.keyframe_scale).
        # Without an acoustic scale the refinement is the only metric anchor.
        s_own = s if self.config.keyframes.keyframe_scale == "refined" or not scale_known else 1.0
        state = FrameState(
            frame.index,
            float(frame.timestamp),
            T_Wf,
            img,
            enc,
            s_own * X_ff,
            C_ff.clone(),
            s_m=s_m,
            s_p=s_own,
            scale_verified=verified,
        )
        if a_match < th.tau_r or not verified:
            self.mode = "recovery"
            self.recent.append(state)
            r.mode = "recovery"
            if not verified:
                r.note = "no acoustic scale and no scale refinement: not fused"
            timer.lap("fuse")
            return r
        new_kf = False
        if ref.keyframe_id is None:
            new_kf = True  # leaving recovery against a non-keyframe: f starts a keyframe
        else:
            Tm = torch.as_tensor(T_kf, dtype=torch.float32, device=self.device)
            X_in_k = (s * X_kf) @ Tm[:3, :3].T + Tm[:3, 3]
            kc = self.config.keyframes
            ref.update(X_in_k, C_kf, kc.filtering_mode, kc.update_floor)
            new_kf = min(a_match, a_unique) < th.tau_k
        self.mode = "track"
        timer.lap("fuse")
        if new_kf:
            consecutive = None
            if ref.keyframe_id is not None:
                consecutive = (ref, idx, valid, Q, a_match)
            self._add_keyframe(state, D_A, consecutive, timer)
            r.mode, r.keyframe_id = "keyframe", state.keyframe_id
        else:
            self.recent.append(state)
        return r

    # ------------------------------------------------------------------ keyframes + graph
    def _add_keyframe(self, state: FrameState, D_A: torch.Tensor, consecutive, timer) -> None:
        th = self.config.thresholds
        kid = len(self.map)
        state.keyframe_id = kid
        state.D_A = D_A
        self.map.keyframes.append(state)
        self.graph.add_node(kid)
        T_arm = torch.as_tensor(state.T_WC, dtype=torch.float64, device=self.device)
        init = sim3.from_matrix(T_arm)
        linked: list[int] = []
        if consecutive is not None:
            ref, idx, valid, Q, frac = consecutive
            if frac > th.tau_f:
                self.graph.add_factor(
                    Factor(kid, ref.keyframe_id, idx, self.query_idx, valid, Q, frac)
                )
                linked.append(ref.keyframe_id)
        for c in self._edge_candidates(state, exclude=set(linked)):
            f = self._edge_factor(state, c)
            if f is not None and f.match_frac > th.tau_f:
                self.graph.add_factor(f)
                linked.append(c.keyframe_id)  # type: ignore[arg-type]
        if linked:
            # start from the linked keyframe's optimised pose and the arm's relative motion
            k0 = linked[0]
            T_rel = sim3.from_matrix(
                torch.as_tensor(
                    invert_pose(self.map.keyframes[k0].T_WC) @ state.T_WC, device=self.device
                )
            )
            init = sim3.mul(self.map.poses[k0], T_rel)
        self.map.poses[kid] = init
        nodes = {k.keyframe_id: GraphNode(k.X, k.C_mean) for k in self.map.keyframes}
        rep = self.graph.optimize(self.map.poses, nodes, touching={kid})  # type: ignore[arg-type]
        self.solve_reports.append(rep)
        self._realign()
        self.recent.clear()
        self.recent.append(state)
        self._warm = None
        timer.lap("graph")

    def _edge_candidates(self, state: FrameState, exclude: set[int]) -> list[FrameState]:
        g = self.config.graph
        if g.edge_candidates == 0 or len(self.map) < 2:
            return []
        others = [k for k in self.map.keyframes[:-1] if k.keyframe_id not in exclude]
        if not others:
            return []
        P = np.stack([k.T_WC for k in others])
        d = np.linalg.norm(P[:, :3, 3] - state.T_WC[:3, 3], axis=-1)
        cosang = np.clip(P[:, :3, 2] @ state.T_WC[:3, 2], -1, 1)
        ok = (d < g.candidate_max_distance) & (
            cosang > math.cos(math.radians(g.candidate_max_angle_deg))
        )
        order = [i for i in np.argsort(d) if ok[i]][: g.edge_candidates]
        return [others[i] for i in order]

    def _edge_factor(self, a: FrameState, b: FrameState) -> Factor | None:
        """Directed factor (ref a, query b) from the backend's prediction of the pair (a, b)."""
        pred = self._predict(a.enc, b.enc, a.T_WC, b.T_WC)
        est, ok = self._scale(pred.X_ii, pred.C_i, a.D_A)
        if not ok:
            return None
        X_i = (est.scale * pred.X_ii).reshape(-1, 3)
        X_ji = (est.scale * pred.X_ji).reshape(-1, 3)
        idx, valid, Q, _, frac, _ = self._match(
            X_i, X_ji, pred.D_i, pred.D_j, pred.Q_i, pred.Q_j, pred.C_i, b.C_mean
        )
        return Factor(a.keyframe_id, b.keyframe_id, idx, self.query_idx, valid, Q, frac)  # type: ignore[arg-type]

    def _realign(self) -> None:
        """The alignment ``X`` per component (paper: ``T_Wk ≈ X T̃_Wk``).

        Rigid by default. With ``graph.align_with_scale`` the arm also sets the metric scale:
        a component whose arm camera centres span at least ``graph.align_min_extent`` gets its
        own Sim(3) ``X``; a shorter one (one keyframe, or a few close together, where a scale
        fit is noise) gets the extent-weighted mean scale of the long ones, applied before its
        rigid fit, or stays rigid when there is none yet.
        """
        g = self.config.graph
        comps = self.graph.components()
        T_arm = {k.keyframe_id: k.T_WC for k in self.map.keyframes}
        data = []
        for comp in comps:
            T_opt = torch.stack([self.map.poses[k] for k in comp])
            T_ref = torch.as_tensor(np.stack([T_arm[k] for k in comp]), device=self.device)
            c = T_ref[:, :3, 3]
            extent = float((c - c.mean(0)).norm(dim=-1).max()) * 2.0
            data.append((comp, T_opt, T_ref, extent))
        fitted: dict[int, torch.Tensor] = {}
        if g.align_with_scale:
            for comp, T_opt, T_ref, extent in data:
                if extent >= g.align_min_extent:
                    fitted[comp[0]] = align_poses(T_opt, T_ref, with_scale=True)
        s_glob = None
        if fitted:
            long = [(float(sim3.scale(fitted[c[0]])), e) for c, _, _, e in data if c[0] in fitted]
            s_glob = sum(s * e for s, e in long) / sum(e for _, e in long)
        for comp, T_opt, T_ref, _ in data:
            X = fitted.get(comp[0])
            if X is None and s_glob is not None:
                S = sim3.identity(dtype=T_opt.dtype, device=T_opt.device)
                S[7] = s_glob
                X = sim3.mul(align_poses(sim3.mul(S, T_opt), T_ref), S)
            if X is None:
                X = align_poses(T_opt, T_ref, with_scale=False)
            self.map.alignment[comp[0]] = X
            for k in comp:
                self.map.component_of[k] = comp[0]

    # ------------------------------------------------------------------ products
    def world_pose(self, kid: int) -> torch.Tensor:
        """Final camera-to-world Sim(3) (8,) of keyframe ``kid``: ``X_c · T̃_k``, or with
        ``graph.world_poses: arm`` the arm's pose of the keyframe with that scale.

        Why ``arm``: the ray factors hold the keyframes' pointmaps together but let their
        rotations drift along a chain (degrees over a pass, where the arm is good to a few
        tenths), and one ``X`` per component cannot undo a drift; the scale, which the arm
        cannot give, stays the graph's (docs/fusion.md, "World poses").
        """
        T = sim3.mul(self.map.alignment[self.map.component_of[kid]], self.map.poses[kid])
        if self.config.graph.world_poses == "arm":
            T_arm = torch.as_tensor(self.map.keyframes[kid].T_WC, device=T.device)
            T = torch.cat((sim3.from_matrix(T_arm).to(T.dtype)[:7], T[7:]))
        return T

    def point_cloud(
        self, conf: float | None = None, *, free_space: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Metric map: points (M, 3) float32 world, colours (M, 3) uint8, keyframe id (M,).

        Every keyframe pixel with ``C̄ > conf`` (default ``export_conf``), less those on a
        depth edge when ``keyframes.depth_edge_rel`` is set
        (:func:`~sonar_mast3r.fusion.visibility.depth_edges`), and, when
        ``keyframes.free_space_margin`` is set and ``free_space``, less the points that other
        keyframes saw through by more than that margin (:meth:`drop_seen_through`).
        """
        kc = self.config.keyframes
        conf = kc.export_conf if conf is None else conf
        if free_space and kc.free_space_margin is not None:
            return self.drop_seen_through(self.point_cloud(conf, free_space=False), conf)[0]
        pts, cols, ids = [], [], []
        for kf in self.map.keyframes:
            m = (kf.C_mean > conf) & torch.isfinite(kf.X).all(-1)
            if kc.depth_edge_rel is not None:
                z = kf.X.reshape(1, self.H, self.W, 3)[..., 2]
                m &= ~depth_edges(z, kc.depth_edge_radius, kc.depth_edge_rel).reshape(m.shape)
            P = sim3.act(self.world_pose(kf.keyframe_id).float(), kf.X[m].float())  # type: ignore[arg-type]
            col = self._colors.get(kf.keyframe_id)  # type: ignore[arg-type]
            if col is None:  # a keyframe's image never changes: correct it once
                col = correct_colors(kf.image, self.config.keyframes.color_correction)
                col = self._colors[kf.keyframe_id] = col.reshape(-1, 3)  # type: ignore[index]
            pts.append(P.cpu().numpy())
            cols.append(col[m.cpu().numpy()])
            ids.append(np.full(int(m.sum()), kf.keyframe_id, dtype=np.int32))
        if not pts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32)
        return np.concatenate(pts), np.concatenate(cols), np.concatenate(ids)

    def refine_depths(self, cfg: DepthRefineConfig | None = None) -> RefineResult | None:
        """Fit and apply the keyframes' depth distortions for consistency (``fusion.refine``).

        Each keyframe's canonical pointmap is rescaled along its pixel rays in place, so
        :meth:`point_cloud` and the run files carry the corrected depths. Returns the fit, or
        None with fewer than two keyframes.
        """
        cfg = cfg or self.config.refine
        kfs = self.map.keyframes
        if len(kfs) < 2:
            return None
        H, W = self.H, self.W
        zs, valid, moved, Rs, ts = [], [], [], [], []
        for kf in kfs:
            T = self.world_pose(kf.keyframe_id).double()  # type: ignore[arg-type]
            M, s = sim3.matrix(T), sim3.scale(T)
            X = kf.X.reshape(H, W, 3).double()
            z = X[..., 2] * s
            has_depth = torch.isfinite(X).all(-1) & (z > cfg.min_depth)
            zs.append(torch.where(has_depth, z, torch.ones_like(z)))
            valid.append(has_depth & (kf.C_mean.reshape(H, W) > cfg.conf))
            moved.append(has_depth)
            Rs.append(M[:3, :3] / s)
            ts.append(M[:3, 3])
        kd = KeyframeDepths(
            torch.stack(zs),
            torch.stack(valid),
            torch.stack(Rs),
            torch.stack(ts),
            torch.as_tensor(self.camera.K, dtype=torch.float64, device=self.device),
        )
        res = fit_distortions(kd, cfg)
        z2 = apply_distortion(kd.z, kd.K, res.theta)
        for k, kf in enumerate(kfs):
            # every finite pixel moves along its ray, confident or not (one model per keyframe)
            ratio = torch.where(moved[k] & (z2[k] > 0), z2[k] / kd.z[k], torch.ones_like(z2[k]))
            X = kf.X.reshape(H, W, 3)
            kf.X = (X * ratio[..., None].to(X.dtype)).reshape(kf.X.shape)
        return res

    def drop_seen_through(
        self, cloud: tuple[np.ndarray, np.ndarray, np.ndarray], conf: float | None = None
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], int]:
        """``cloud`` (points, colours, keyframe ids, as :meth:`point_cloud` with
        ``free_space=False``) less the points that other keyframes saw through by more than
        ``keyframes.free_space_margin``, and how many went: at least ``free_space_votes`` of
        them, among those that see the point from no farther away (``free_space_judges:
        nearer``) or among all (``all``)."""
        kc = self.config.keyframes
        if kc.free_space_margin is None:
            return cloud, 0
        pts, cols, ids = cloud
        keep = ~self.seen_through(
            pts,
            kc.free_space_margin,
            conf,
            keyframe_ids=ids,
            nearer=kc.free_space_judges == "nearer",
            votes=kc.free_space_votes,
        )
        return (pts[keep], cols[keep], ids[keep]), int((~keep).sum())

    def _views(self, conf: float) -> tuple[torch.Tensor, ...]:
        """The keyframes as :func:`~sonar_mast3r.fusion.visibility.seen_through` reads them
        (row k = keyframe id k): rotations (B, 3, 3), centres (B, 3), metric z (B, H, W),
        ``C̄ > conf`` masks and K, at the world poses (:meth:`world_pose`), float64."""
        Rs, cs, zs, oks = [], [], [], []
        for kf in self.map.keyframes:
            T = self.world_pose(kf.keyframe_id).to(device=self.device, dtype=torch.float64)  # type: ignore[arg-type]
            M, s = sim3.matrix(T), sim3.scale(T)
            z = kf.X.reshape(self.H, self.W, 3)[..., 2].double() * s
            Rs.append(M[:3, :3] / s)
            cs.append(M[:3, 3])
            zs.append(z)
            oks.append((kf.C_mean.reshape(self.H, self.W) > conf) & torch.isfinite(z))
        K = torch.as_tensor(self.camera.K, dtype=torch.float64, device=self.device)
        return torch.stack(Rs), torch.stack(cs), torch.stack(zs), torch.stack(oks), K

    def seen_through(
        self,
        points: np.ndarray,
        margin: float,
        conf: float | None = None,
        *,
        keyframe_ids: np.ndarray | None = None,
        nearer: bool = True,
        votes: int = 1,
    ) -> np.ndarray:
        """Boolean mask (N,): the points (N, 3, world, metres) that some keyframe's camera saw
        through, i.e. that project into a keyframe pixel with confidence ``C̄ > conf`` (default
        ``export_conf``) whose depth lies more than ``margin`` metres beyond the point's
        (:func:`~sonar_mast3r.fusion.visibility.seen_through`).

        That pixel's ray crossed the point's place on its way to a surface farther away, so the
        camera reports free space there (used to keep the acoustic fill out of what the camera
        saw). ``keyframe_ids`` (N,): the points are the map's own (:meth:`point_cloud`'s ids);
        then only the other keyframes judge it, and with ``nearer`` only those that see it from
        no farther away. ``votes``: how many keyframes must have seen through a point.
        """
        conf = self.config.keyframes.export_conf if conf is None else conf
        if not self.map.keyframes:
            return np.zeros(len(points), dtype=bool)
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float64, device=self.device)
        source = None
        if keyframe_ids is not None:  # keyframe ids are the rows of the map (0, 1, ...)
            source = torch.as_tensor(np.asarray(keyframe_ids), dtype=torch.long)
            if source.shape != (len(pts),):
                raise ValueError(f"keyframe_ids: expected ({len(pts)},), got {tuple(source.shape)}")
            if len(source) and not (0 <= int(source.min()) <= int(source.max()) < len(self.map)):
                raise ValueError("keyframe_ids names a keyframe the map does not have")
        R, c, z, ok, K = self._views(conf)
        return (
            seen_through(pts, R, c, z, ok, K, margin, source=source, nearer=nearer, votes=votes)
            .cpu()
            .numpy()
        )

    def summary(self) -> dict[str, Any]:
        modes: dict[str, int] = {}
        for r in self.results:
            modes[r.mode] = modes.get(r.mode, 0) + 1
        return {
            "frames": len(self.results),
            "modes": modes,
            "keyframes": len(self.map),
            "components": [list(c) for c in self.graph.components()],
            "edges": self.graph.edges(),
        }


def run_offline(
    pipeline: Pipeline,
    frames: Iterable[CameraFrame],
    *,
    progress: bool = False,
    total: int | None = None,
) -> list[FrameResult]:
    """Process every frame in order."""
    frames = list(frames)
    if not progress:
        return [pipeline.step(f) for f in frames]
    from rich.progress import Progress

    out = []
    with Progress(transient=True) as bar:
        task = bar.add_task("fusing camera frames", total=total or len(frames))
        for f in frames:
            out.append(pipeline.step(f))
            bar.advance(task)
    return out


def run_realtime(
    pipeline: Pipeline,
    frames: Sequence[CameraFrame],
    *,
    speed: float = 1.0,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> list[FrameResult]:
    """Replay frames at sensor rate (their timestamps, ``speed`` x real time).

    Whenever processing falls behind, the frames that arrived meanwhile are dropped (recorded as
    ``dropped``) and the newest one is processed, as a live system would.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ConfigError(f"speed must be a positive, finite factor of real time, got {speed}")
    if not frames:
        return []
    ts = np.array([f.timestamp for f in frames], dtype=np.float64)
    t0, ts0 = clock(), ts[0]
    out: list[FrameResult] = []
    i = 0
    while i < len(frames):
        now = (clock() - t0) * speed
        arrived = int(np.searchsorted(ts - ts0, now, side="right")) - 1
        if arrived < i:
            sleep(max(0.0, (ts[i] - ts0 - now) / speed))
            continue
        for k in range(i, arrived):
            out.append(pipeline.drop(frames[k]))
        out.append(pipeline.step(frames[arrived]))
        i = arrived + 1
    return out


__all__ = [
    "STAGES",
    "AcousticDepth",
    "FrameResult",
    "GridDepth",
    "Pipeline",
    "PipelineObserver",
    "SonarMast3rError",
    "StepInfo",
    "run_offline",
    "run_realtime",
]
