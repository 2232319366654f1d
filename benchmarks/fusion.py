"""Speed of the fusion pipeline: milliseconds per stage and frames/s at 512x384.

Workload: a fisheye camera pass over the analytic test scene (``tests/doubles.py``: textured
floor + spheres, 640x480 fisheye rectified to the network's 512x384 pinhole), the acoustic depth
rendered from that scene's 1 cm occupancy grid with the real ``acoustic.render`` code. Backends:

* ``stereo`` (default): the classical DIS-flow backend (``models.stereo``);
* ``mast3r``: our MASt3R network, official ViT-L size with random weights (timing only; use
  ``--device cuda``);
* ``double``: the ground-truth test double (isolates the fusion stages from the backend).

Prints per-stage mean/median milliseconds from ``frames.jsonl``-style records, end-to-end
frames/s (wall clock) and frames per CPU-second of this process (meaningful on a shared box),
then matching alone and the factor-graph Gauss-Newton alone.

    python benchmarks/fusion.py [--backend stereo|mast3r|double] [--config fusion_realtime_cpu]
                                [--frames 30] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.doubles import (  # noqa: E402
    GroundTruthPointmapDouble,
    analytic_grid,
    register_dataset,
    synthetic_dataset,
)

from sonar_mast3r.fusion import graph, sim3  # noqa: E402
from sonar_mast3r.fusion import pipeline as pipeline_module  # noqa: E402
from sonar_mast3r.fusion.config import load_fusion_config  # noqa: E402
from sonar_mast3r.fusion.matching import MatchingParams, match, stride_queries  # noqa: E402
from sonar_mast3r.fusion.pipeline import STAGES, GridDepth  # noqa: E402
from sonar_mast3r.runtime import resolve_device  # noqa: E402


def make_backend(name: str, dev: torch.device, ds, cfg, checkpoint: str | None = None):
    if name == "stereo":
        from sonar_mast3r.models.stereo import StereoConfig

        return StereoConfig().setup(device=dev)
    if name == "double":
        rect = cfg.rectify.setup(ds.optical.camera)
        model = GroundTruthPointmapDouble(rect.camera, device=str(dev))
        register_dataset(model, ds, rect)
        return model
    if name == "mast3r":
        from sonar_mast3r.models.mast3r import Mast3rBackend

        if checkpoint:
            return Mast3rBackend.from_checkpoint(checkpoint, device=dev)

        spec = importlib.util.spec_from_file_location(
            "bench_mast3r", REPO / "benchmarks" / "mast3r.py"
        )
        mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
        return Mast3rBackend(mod.random_model(dev), dev)
    raise SystemExit(f"unknown backend {name!r}")


def bench_pipeline(args, dev) -> None:
    cfg = load_fusion_config(args.config)
    ds = synthetic_dataset(
        args.frames, width=640, height=480, path_length=0.04 * args.frames, seed=1
    )
    model = make_backend(args.backend, dev, ds, cfg, args.checkpoint)
    depth = GridDepth(analytic_grid(voxel=0.02), device=dev)
    pipe = cfg.setup(model, depth, ds.optical.camera, device=str(dev))
    # CPU time of every matching call (tracking and graph edges) and of every Gauss-Newton solve
    # (one per new keyframe) inside the run, measured around the pipeline's own calls
    calls: dict[str, list[float]] = {"match": [], "gn": []}

    def timed(key, fn):
        def wrapper(*a, **k):
            c = time.process_time()
            out = fn(*a, **k)
            calls[key].append(1e3 * (time.process_time() - c))
            return out

        return wrapper

    match_orig = pipeline_module.match
    pipeline_module.match = timed("match", match_orig)
    pipe.graph.optimize = timed("gn", pipe.graph.optimize)  # type: ignore[method-assign]
    try:
        pipe.step(ds.optical.frames[0])  # warm-up (first keyframe)
        calls["match"].clear()
        calls["gn"].clear()
        t0, c0 = time.perf_counter(), time.process_time()
        for f in ds.optical.frames[1:]:
            pipe.step(f)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        pipeline_module.match = match_orig
    n = len(ds.optical.frames) - 1
    rows = pipe.results[1:]
    print(
        f"pipeline  backend={model.name} device={dev} threads={torch.get_num_threads()} "
        f"config={args.config} image={pipe.W}x{pipe.H} query_stride={cfg.matching.query_stride}"
    )
    print(f"  modes: {pipe.summary()['modes']}, keyframes {len(pipe.map)}")
    print(f"  {'stage':10s} {'mean ms':>9s} {'median ms':>10s} {'mean CPU ms':>12s}")
    for s in STAGES:
        v = [r.ms.get(s, 0.0) for r in rows]
        c = [r.cpu_ms.get(s, 0.0) for r in rows]
        print(
            f"  {s:10s} {statistics.fmean(v):9.1f} {statistics.median(v):10.1f} "
            f"{statistics.fmean(c):12.1f}"
        )
    print(
        f"  end to end: {n / wall:.2f} frames/s wall, {n / max(cpu, 1e-9):.2f} frames per "
        f"CPU-second ({n} frames, {wall:.1f} s wall, {cpu:.1f} s CPU)"
    )
    for key, label in (("match", "matching call"), ("gn", "Gauss-Newton solve (per keyframe)")):
        v = calls[key]
        if v:
            print(
                f"  {label}: {len(v)} calls, mean {statistics.fmean(v):.1f} ms CPU, "
                f"median {statistics.median(v):.1f}, max {max(v):.1f}"
            )
    if pipe.graph.factors:
        print(
            f"  final graph: {len(pipe.map)} keyframes, {len(pipe.graph.factors)} factors, "
            f"components {[len(c) for c in pipe.graph.components()]}"
        )


def scene_pair(H: int, W: int, dev):
    """Two 512x384-style views of the analytic scene 3 cm apart: (X1, X2 in camera 1, D1, D2)."""
    from tests.doubles import cast_scene, look_at, world_descriptors

    from sonar_mast3r.io import PinholeCamera

    cam = PinholeCamera(W, H, 0.9 * W, 0.9 * W, (W - 1) / 2, (H - 1) / 2)
    rays = cam.rays(dtype=torch.float64)
    out = []
    for pos, tgt in (((0.0, 0.0, 0.45), (0.1, 0.0, 0.0)), ((0.03, 0.01, 0.44), (0.12, 0.01, 0.0))):
        T = torch.as_tensor(look_at(np.array(pos), np.array(tgt)))
        d = cast_scene(T[:3, 3], rays @ T[:3, :3].T)
        out.append((T, d.unsqueeze(-1) * rays))
    (T1, X1), (T2, X2c) = out
    T12 = torch.linalg.inv(T1) @ T2
    X2 = X2c @ T12[:3, :3].T + T12[:3, 3]
    D1 = world_descriptors(X1 @ T1[:3, :3].T + T1[:3, 3])
    D2 = world_descriptors(X2c @ T2[:3, :3].T + T2[:3, 3])
    return tuple(t[None].float().to(dev) for t in (X1, X2, D1, D2))


def bench_matching(args, dev, cfg) -> None:
    """Matching alone at the preset's query stride, on two inputs: the analytic scene pair (most
    queries converge within a few LM steps) and i.i.d. noise pointmaps (few converge: every LM
    step runs), each with the default (bilinear) and upstream's Scharr Jacobian."""
    H, W = cfg.rectify.height, cfg.rectify.width
    g = torch.Generator().manual_seed(0)
    X1 = (torch.randn(1, H, W, 3, generator=g) * 0.05 + torch.tensor([0, 0, 0.5])).to(dev)
    X2 = X1 + 0.002 * torch.randn(1, H, W, 3, generator=g).to(dev)
    D = torch.nn.functional.normalize(torch.randn(1, H, W, 24, generator=g), dim=-1).to(dev)
    m = cfg.matching
    p = MatchingParams(
        m.max_iter, m.lambda_init, m.convergence_thresh, m.dist_thresh, m.radius, m.dilation_max
    )
    q = stride_queries(H, W, m.query_stride, dev)
    inputs = {"scene": scene_pair(H, W, dev), "noise": (X1, X2, D, D)}
    for name, (A, B, DA, DB) in inputs.items():
        for label, params in (
            ("iterative projection", replace(p, radius=0)),
            ("iterative projection, Scharr Jacobian", replace(p, radius=0, jacobian="scharr")),
            ("projection + descriptor refinement", p),
        ):
            res = match(A, B, DA, DB, query_idx=q, params=params)
            ts, cs = [], []
            for _ in range(args.repeats):
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                t, c = time.perf_counter(), time.process_time()
                match(A, B, DA, DB, query_idx=q, params=params)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                ts.append(1e3 * (time.perf_counter() - t))
                cs.append(1e3 * (time.process_time() - c))
            print(
                f"matching  {name:5s} {label}: {statistics.median(ts):.1f} ms median wall, "
                f"{min(cs):.1f} ms CPU (best of {args.repeats}; {q.numel()} queries, {W}x{H}, "
                f"radius {params.radius}, dilation {params.dilation_max}, "
                f"{float(res.valid.float().mean()):.0%} valid)"
            )


def bench_graph(args, dev, cfg) -> None:
    H, W = cfg.rectify.height, cfg.rectify.width
    n = H * W
    q = stride_queries(H, W, cfg.matching.query_stride, dev)
    g = torch.Generator().manual_seed(0)
    K = args.keyframes
    Pw = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [0.3, 0.3, 0.05], dtype=torch.float64
    )
    poses = {
        k: sim3.exp(torch.tensor([0.03 * k, 0, 0.5, 0, 0, 0.01 * k, 0], dtype=torch.float64)).to(
            dev
        )
        for k in range(K)
    }
    nodes = {
        k: graph.GraphNode(
            sim3.act(sim3.inv(poses[k]), Pw.to(dev)).float(), torch.full((n,), 5.0, device=dev)
        )
        for k in range(K)
    }
    fg = graph.FactorGraph(graph.GraphParams(max_iters=cfg.graph.max_iters))
    for k in range(1, K):
        for a in (k - 1, max(k - 2, 0)):
            if a != k:
                fg.add_factor(
                    graph.Factor(
                        k,
                        a,
                        q,
                        q,
                        torch.ones(q.numel(), dtype=torch.bool, device=dev),
                        torch.full((q.numel(),), 4.0, device=dev),
                    )
                )
    est = {
        k: (
            v
            if k == 0
            else sim3.retr(v, 0.01 * torch.randn(7, generator=g, dtype=torch.float64).to(dev))
        )
        for k, v in poses.items()
    }
    ts, cs = [], []
    for _ in range(args.repeats):
        est_r = {k: v.clone() for k, v in est.items()}
        t, c = time.perf_counter(), time.process_time()
        rep = fg.optimize(est_r, nodes)
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    dt, dc = statistics.median(ts), min(cs)
    print(
        f"gauss-newton  {K} keyframes, {len(fg.factors)} factors x {q.numel()} pixels, "
        f"{rep.iterations[0]} iterations: {1e3 * dt:.0f} ms "
        f"({1e3 * dt / max(rep.iterations[0], 1):.0f} "
        f"ms per iteration) median wall; {1e3 * dc:.0f} ms CPU (best of {args.repeats})"
    )


CALIBRATION_GRID = [
    {"thresholds": {"tau_c": 1.1}},
    {"thresholds": {"tau_c": 1.3}},
    {"thresholds": {"tau_c": 1.5}},
    {"thresholds": {"tau_c": 2.0}},
    {"thresholds": {"tau_c": 1.3, "tau_q": 1.0}},
    {"thresholds": {"tau_c": 1.3, "tau_q": 4.0}},
    {"thresholds": {"tau_c": 1.3, "tau_f": 0.05}},
    {"thresholds": {"tau_c": 1.3, "tau_f": 0.2}},
]
"""One-at-a-time sweep around the base (``--config`` + ``--calib-base``)."""


def map_errors(pipe, ds) -> np.ndarray:
    """Per exported map point: distance (m) to the true surface point of its pixel.

    The pixel's true world point is the ground-truth depth along its ray from the *true* camera
    pose; the map point comes from the pipeline's final keyframe pose and canonical pointmap.
    """
    conf = pipe.config.keyframes.export_conf
    rays = pipe.camera.rays(dtype=torch.float64).reshape(-1, 3)
    errs = []
    for kf in pipe.map.keyframes:
        m = (kf.C_mean > conf) & torch.isfinite(kf.X).all(-1)
        P = sim3.act(pipe.world_pose(kf.keyframe_id), kf.X[m].double())
        d = torch.as_tensor(pipe.rectifier.depth(ds.optical.frames[kf.frame_index].depth))
        T = torch.as_tensor(ds.ground_truth.camera_poses[kf.frame_index])
        G = (d.reshape(-1)[m].double().unsqueeze(-1) * rays[m]) @ T[:3, :3].T + T[:3, 3]
        e = (P - G).norm(dim=-1)
        errs.append(e[torch.isfinite(e)].numpy())
    return np.concatenate(errs) if errs else np.zeros(0)


def calibrate(args, dev) -> None:
    """Sweep the thresholds one at a time on simulated datasets (stereo or MASt3R backend)."""
    import json
    import tempfile

    from sonar_mast3r.acoustic.carve import CarveConfig, carve
    from sonar_mast3r.fusion.config import FusionConfig, _merge, _read_yaml, preset_path
    from sonar_mast3r.io import load_dataset
    from sonar_mast3r.models.stereo import StereoConfig
    from sonar_mast3r.sim import load_config, preset_ntu, simulate

    W, H = (int(v) for v in args.calib_res.split("x"))
    base = _merge(_read_yaml(preset_path(args.config)), {"rectify": {"width": W, "height": H}})
    base = _merge(base, json.loads(args.calib_base))
    tmp = (
        Path(args.calib_data) if args.calib_data else Path(tempfile.mkdtemp(prefix="fusion_calib_"))
    )
    sets = []
    for preset in args.calib_presets.split(","):
        if (tmp / preset / "meta.json").is_file():  # reuse a simulated dataset
            ds = load_dataset(tmp / preset)
            ds.optical.frames = ds.optical.frames[: args.frames]
            grid = (
                ds.ground_truth.occupancy
                if args.calib_grid == "gt"
                else carve(ds.acoustic, CarveConfig(device=str(dev))).grid
            )
            sets.append((preset, ds, grid))
            print(f"calibration data: {tmp / preset} (reused)", flush=True)
            continue
        cfg = load_config(
            "tiny",
            **{
                "seed": 0,
                "camera_frames": args.frames,
                "sonar_frames": 60,
                "camera.width": 2 * W,
                "camera.height": 2 * H,
                "water.ntu": preset_ntu(preset),
                "timing.cam_latency_s": 0.0,
                "timing.cam_jitter_s": 0.0,
                "trajectory.object_centric.objects": ["brick", "mug"],
            },
        )
        t = time.perf_counter()
        ds = simulate(cfg, tmp / preset)
        ds = load_dataset(tmp / preset)
        grid = (
            ds.ground_truth.occupancy
            if args.calib_grid == "gt"
            else carve(ds.acoustic, CarveConfig(device=str(dev))).grid
        )
        print(
            f"calibration data: preset {preset} ({preset_ntu(preset)} NTU), "
            f"{len(ds.optical.frames)} frames, carved {grid.shape} "
            f"in {time.perf_counter() - t:.0f} s"
        )
        sets.append((preset, ds, grid))
    print(
        f"{'override':42s} "
        + " ".join(f"{p + ': prec@2cm good kf rec comp':>34s}" for p, _, _ in sets)
    )
    if args.backend == "mast3r":
        if not args.checkpoint:
            raise SystemExit("--calibrate --backend mast3r needs --checkpoint (real weights)")
        model = make_backend("mast3r", dev, None, None, args.checkpoint)
    else:
        model = StereoConfig().setup(device=dev)
    for over in CALIBRATION_GRID:
        cfg = FusionConfig.model_validate(_merge(base, over))
        cells = []
        for _, ds, grid in sets:
            pipe = cfg.setup(model, GridDepth(grid, device=dev), ds.optical.camera, device=str(dev))
            for f in ds.optical.frames:
                pipe.step(f)
            e = map_errors(pipe, ds)
            modes = pipe.summary()["modes"]
            prec = float((e < 0.02).mean()) if len(e) else 0.0
            cells.append(
                f"{prec:9.3f} {int((e < 0.02).sum()):7d} {len(pipe.map):3d} "
                f"{modes.get('recovery', 0):3d} {len(pipe.graph.components()):4d}"
            )
        label = (
            ",".join(f"{k}.{kk}={vv}" for k, v in over.items() for kk, vv in v.items())
            or "defaults"
        )
        print(f"{label:42s} " + " ".join(f"{c:>34s}" for c in cells), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="stereo", choices=("stereo", "mast3r", "double"))
    ap.add_argument("--config", default="fusion_stereo")
    ap.add_argument("--checkpoint", default=None, help="MASt3R weights (else random weights)")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keyframes", type=int, default=8)
    ap.add_argument("--skip-pipeline", action="store_true")
    ap.add_argument("--calibrate", action="store_true", help="threshold sweep on simulated data")
    ap.add_argument("--calib-res", default="256x192", help="network image size for --calibrate")
    ap.add_argument("--calib-presets", default="A,F", help="turbidity presets for --calibrate")
    ap.add_argument("--calib-data", default=None, help="folder of simulated datasets to reuse")
    ap.add_argument(
        "--calib-grid",
        default="gt",
        choices=("gt", "carve"),
        help="acoustic map for --calibrate: the simulator's 1 cm occupancy (isolates the optical "
        "thresholds from the acoustic depth bias) or the 5 cm grid carved from the sonar pass",
    )
    ap.add_argument(
        "--calib-base",
        default='{"thresholds": {"tau_i": 3.0}}',
        help="JSON overrides of the base config (stereo confidences: tau_i = 3)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    if args.calibrate:
        calibrate(args, dev)
        return
    cfg = load_fusion_config(args.config)
    if not args.skip_pipeline:
        bench_pipeline(args, dev)
    bench_matching(args, dev, cfg)
    bench_graph(args, dev, cfg)
    np.set_printoptions(precision=3)


if __name__ == "__main__":
    main()
