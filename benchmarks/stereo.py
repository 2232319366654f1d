"""Speed and accuracy of the classical stereo backend (``sonar_mast3r.models.stereo``).

Speed (``--speed``, default): a 512x384 pair of a textured plane (warped with the homography
of a known pose), timed as

* ``encode``: one image (flow image, descriptors, texture weights);
* ``track``: what the fusion pipeline does per frame: encode the new frame and predict it
  against a keyframe whose encoding is cached (target: >= 10 pairs/s on 2 CPU cores);
* ``pair``: ``predict`` from two raw images (two encodes + flow + triangulation).

Printed: median wall time, median CPU time and minimum CPU time per call.

Accuracy (``--sim DIR``): simulates (once, cached in ``DIR``) ``--frames`` camera frames of
the object-centric pass (approach to ``--objects``, default the rock: 0.8 m -> 0.3 m standoff
with a +-15 deg orbit) at every turbidity preset A..H (same geometry), rectifies
them to pinhole with ``sonar_mast3r.optical.rectify``, predicts pairs (i, i + gap) with the
true relative pose and with the measured (noisy) one, and prints per preset the median
relative depth error against the ground-truth depth on *textured regions* (pixels whose
clear-water image has texture weight > 0.5; the same pixels at every preset), the fraction of
those pixels the backend is confident about (C > 2), the error on the confident pixels, and
the mean C and Q.

    python benchmarks/stereo.py --threads 2
    python benchmarks/stereo.py --threads 2 --hazy --haze-sigma 8   # the stereo_turbid cost
    python benchmarks/stereo.py --sim /tmp/stereo_sim --frames 120 --threads 2 [--haze-sigma 8]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from sonar_mast3r.models.stereo import StereoConfig

W, H = 512, 384


def synthetic_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Textured fronto-parallel plane at 0.6 m seen from two cameras 4 cm apart (homography)."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((H, W), np.float32)
    for sigma in (1, 2, 4, 8):
        n = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), sigma)
        tex += n / n.std()
    img_i = np.clip(128 + 30 * tex, 0, 255).astype(np.uint8)
    f = 300.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    T_ij = np.eye(4)
    T_ij[:3, 3] = [0.04, 0.005, 0.0]
    # A plane z = d in frame i maps into image j by K (I - t_ji n^T / d) K^-1 with t_ji = -t_ij.
    n, d = np.array([0.0, 0.0, 1.0]), 0.6
    Hm = K @ (np.eye(3) + np.outer(T_ij[:3, 3], n) / d) @ np.linalg.inv(K)
    img_j = cv2.warpPerspective(
        img_i, np.linalg.inv(Hm), (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    to3 = lambda g: np.repeat(g[..., None], 3, -1)  # noqa: E731
    return to3(img_i), to3(img_j), T_ij, K


def hazy(img: np.ndarray, seed: int) -> np.ndarray:
    """A murky-water version of ``img``: a bright lamp glow over 4 % of the texture's
    contrast, plus sensor noise of 1 gray level (the regime of presets D-F)."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0, 1, W)[None, :]
    v = np.linspace(0, 1, H)[:, None]
    glow = 150 + 70 * np.exp(-((u - 0.5) ** 2 + (v - 0.6) ** 2) / 0.08)
    x = glow + 0.04 * (img[..., 0].astype(np.float64) - 128) + rng.standard_normal((H, W))
    return np.repeat(np.clip(x, 0, 255).astype(np.uint8)[..., None], 3, -1)


def to_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 127.5 - 1


def timed(fn, runs: int, warmup: int) -> tuple[float, float, float]:
    """Median wall-clock seconds, median and minimum process CPU seconds (all threads) of
    ``fn()`` (the minimum is the steadier figure on a loaded machine)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), min(cpu)


def speed(cfg: StereoConfig, runs: int, warmup: int, murky: bool = False) -> dict:
    model = cfg.setup()
    img_i, img_j, T_ij, K = synthetic_pair()
    if murky:
        img_i, img_j = hazy(img_i, 1), hazy(img_j, 2)
    a, b = to_tensor(img_i), to_tensor(img_j)
    T, Kt = torch.from_numpy(T_ij)[None], torch.from_numpy(K)[None]
    kf = model.encode(a)
    enc_b = model.encode(b)
    res = {}
    for key, fn in (
        ("encode", lambda: model.encode(b)),
        ("predict_encoded", lambda: model.predict_encoded(kf, enc_b, T, Kt)),
        ("track", lambda: model.predict_encoded(kf, model.encode(b), T, Kt)),
        ("pair", lambda: model.predict(a, b, T, Kt)),
    ):
        res[f"{key}_s"], res[f"{key}_cpu_s"], res[f"{key}_cpu_min_s"] = timed(fn, runs, warmup)
    p = model.predict(a, b, T, Kt)
    depth = p.X_ii[0, :, :, 2].numpy()  # the plane is z = 0.6 in frame i
    conf = p.C_i[0].numpy() > 2
    res["plane_median_rel_z_error"] = float(np.median(np.abs(depth[conf] - 0.6) / 0.6))
    res["plane_confident_fraction"] = float(conf.mean())
    res["track_pairs_per_s"] = 1.0 / res["track_s"]
    res["pair_pairs_per_s"] = 1.0 / res["pair_s"]
    return res


def simulate_presets(root: Path, frames: int, objects: tuple[str, ...]) -> dict[str, Path]:
    """Simulate (or reuse) A..H camera-only datasets of the approach to ``objects``."""
    from sonar_mast3r.sim import PRESET_NTU, load_config, simulate_turbidity_sweep

    paths = {k: root / k for k in PRESET_NTU}
    if all((p / "meta.json").is_file() for p in paths.values()):
        return paths
    cfg = load_config(
        "default",
        camera_frames=frames,
        sonar_frames=0,
        **{
            "trajectory.object_centric.objects": list(objects),
            # Few frames stretch the trajectory in time, and the 60 ms logging latency with it
            # (metres of pose error); without it, "meas" poses carry the arm-encoder noise only.
            "timing.cam_latency_s": 0.0,
            "timing.cam_jitter_s": 0.0,
        },
    )
    simulate_turbidity_sweep(
        cfg, list(PRESET_NTU), out=root, overwrite=True, progress=True, contact_sheet=True
    )
    return paths


def accuracy(
    cfg: StereoConfig, root: Path, frames: int, gap: int, n_pairs: int, objects: tuple[str, ...]
) -> dict:
    from sonar_mast3r.io import load_dataset
    from sonar_mast3r.optical.rectify import Rectifier, RectifyConfig

    paths = simulate_presets(root, frames, objects)
    model = cfg.setup()
    datasets = {k: load_dataset(p) for k, p in paths.items()}
    ref = datasets["A"]
    op = ref.optical
    rect = Rectifier(op.camera, RectifyConfig(width=W, height=H))
    K = torch.from_numpy(rect.camera.K)[None]
    starts = np.linspace(0, len(op.frames) - 1 - gap, n_pairs).round().astype(int)
    pairs = [(int(i), int(i) + gap) for i in starts]
    masks, gts = {}, {}
    for i, _ in pairs:
        r = rect(op.frames[i].image, op.frames[i].depth)
        w_tex = model.encode(to_tensor(r.image)).features.w_tex[0].numpy()
        gts[i] = r.depth
        masks[i] = np.isfinite(r.depth) & (r.depth > 0) & (w_tex > 0.5)
    table = {}
    for name, ds in datasets.items():
        row = {"ntu": float(ds.metadata.get("ntu", float("nan")))}
        for label, poses in (("gt", ds.ground_truth.camera_poses), ("meas", ds.optical.poses())):
            rel_tex, rel_conf, frac, c_mean, q_mean = [], [], [], [], []
            for i, j in pairs:
                T = np.linalg.inv(poses[i]) @ poses[j]
                a = to_tensor(rect.image(ds.optical.frames[i].image))
                b = to_tensor(rect.image(ds.optical.frames[j].image))
                p = model.predict(a, b, torch.from_numpy(T)[None], K)
                d = p.X_ii[0].norm(dim=-1).numpy()
                C = p.C_i[0].numpy()
                gt = gts[i]
                ok = np.isfinite(gt) & (gt > 0)
                rel = np.abs(d - gt) / np.where(ok, gt, 1.0)
                m = masks[i]
                rel_tex.append(rel[m])
                conf = ok & (C > 2)
                rel_conf.append(rel[conf])
                frac.append((C[m] > 2).mean() if m.any() else 0.0)
                c_mean.append(C.mean())
                q_mean.append(p.Q_i.mean().item())
            rt, rc = np.concatenate(rel_tex), np.concatenate(rel_conf)
            row[label] = {
                "median_rel_err_textured": float(np.median(rt)) if rt.size else None,
                "confident_fraction_textured": float(np.mean(frac)),
                "median_rel_err_confident": float(np.median(rc)) if rc.size else None,
                "confident_pixels": int(rc.size),
                "mean_C": float(np.mean(c_mean)),
                "mean_Q": float(np.mean(q_mean)),
            }
        table[name] = row
    return {
        "pairs": pairs,
        "textured_pixels": int(sum(m.sum() for m in masks.values())),
        "presets": table,
    }


def _fmt(x) -> str:
    return "   n/a" if x is None else f"{x:6.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch and OpenCV threads")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--preset", default=None, help="DIS preset (ultrafast | fast | medium)")
    ap.add_argument("--flow-scale", type=float, default=None)
    ap.add_argument("--upsample-width", type=int, default=None, help="flow_upsample_width")
    ap.add_argument(
        "--finest-scale", type=int, default=None, help="DIS finest pyramid level (0: full res)"
    )
    ap.add_argument(
        "--smoothness", type=float, default=None, help="DIS variational refinement alpha"
    )
    ap.add_argument(
        "--haze-sigma", type=float, default=None, help="haze_sigma (local contrast window, px)"
    )
    ap.add_argument("--hazy", action="store_true", help="time a murky version of the pair")
    ap.add_argument("--sim", type=Path, default=None, help="accuracy on simulated A..H in DIR")
    ap.add_argument("--frames", type=int, default=120, help="camera frames to simulate")
    ap.add_argument("--objects", default="rock", help="objects the camera pass visits (a,b)")
    ap.add_argument("--gap", type=int, default=8, help="frame gap of the evaluated pairs")
    ap.add_argument("--pairs", type=int, default=6, help="pairs per preset")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    over = {}
    if args.preset:
        over["flow_preset"] = args.preset
    if args.flow_scale:
        over["flow_scale"] = args.flow_scale
    if args.upsample_width is not None:
        over["flow_upsample_width"] = args.upsample_width or None  # 0: never
    if args.finest_scale is not None:
        over["flow_finest_scale"] = args.finest_scale
    if args.smoothness is not None:
        over["flow_smoothness"] = args.smoothness
    if args.haze_sigma is not None:
        over["haze_sigma"] = args.haze_sigma
    cfg = StereoConfig(**over)
    out: dict = {"config": cfg.model_dump(mode="json"), "threads": args.threads}
    if args.sim is None:
        s = speed(cfg, args.runs, args.warmup, args.hazy)
        out["speed"] = s
        print(
            f"stereo backend, {W}x{H}, {args.threads} threads, DIS {cfg.flow_preset}, "
            f"flow scale {cfg.flow_scale}, upsample width {cfg.flow_upsample_width}, "
            f"finest scale {cfg.flow_finest_scale}, "
            f"smoothness {cfg.flow_smoothness}, haze sigma {cfg.haze_sigma}"
            + (", murky pair" if args.hazy else "")
        )
        for key in ("encode", "predict_encoded", "track", "pair"):
            wall, cpu, cmin = (s[key + k] * 1e3 for k in ("_s", "_cpu_s", "_cpu_min_s"))
            line = f"  {key:16s} {wall:7.1f} ms wall {cpu:7.1f} ms cpu (min {cmin:6.1f})"
            if key in ("track", "pair"):
                line += f"  = {s[key + '_pairs_per_s']:.1f} pairs/s"
            print(line)
        print("  (track = encode the new frame + predict against a cached keyframe encoding)")
        print(
            f"  plane: median rel z error {s['plane_median_rel_z_error']:.4f} on "
            f"{s['plane_confident_fraction']:.0%} confident pixels"
        )
    else:
        acc = accuracy(
            cfg, args.sim, args.frames, args.gap, args.pairs, tuple(args.objects.split(","))
        )
        out["accuracy"] = acc
        print(f"pairs {acc['pairs']}, {acc['textured_pixels']} textured GT pixels")
        print(
            "preset   NTU | pose | med.rel.err textured | conf.frac textured | "
            "med.rel.err conf. | mean C | mean Q"
        )
        for name, row in acc["presets"].items():
            for label in ("gt", "meas"):
                r = row[label]
                print(
                    f"  {name}  {row['ntu']:6.2f} | {label:4s} | "
                    f"{_fmt(r['median_rel_err_textured'])}               | "
                    f"{r['confident_fraction_textured']:6.3f}             | "
                    f"{_fmt(r['median_rel_err_confident'])}            | "
                    f"{r['mean_C']:6.2f} | {r['mean_Q']:6.2f}"
                )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
