"""Acoustic carving and depth-rendering speed on the real tank recording.

Prints frames/s (carving only: preprocessing + voxel update, file loading excluded) for the
``exact`` and ``reference`` modes at 5 cm and 1 cm, on CPU with 1 and 2 threads and on CUDA
when available, then the time to render a 512x384 acoustic depth image from the 5 cm grid
(CPU with 1 and 2 threads, over the recording's camera poses: wall clock and CPU time of this
process).

Besides wall-clock frames/s it prints frames per CPU-second of this process, which stays
meaningful when other jobs share the machine.

    python benchmarks/acoustic.py [--data PATH] [--max-frames N] [--quick] [--render-only]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from sonar_mast3r.acoustic.carve import CarveConfig
from sonar_mast3r.acoustic.render import DepthRenderer, render_depth
from sonar_mast3r.io.dataset import AcousticPass
from sonar_mast3r.io.oasis import read_oasis

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "oasis_tank"


def carve_once(ds, mode: str, voxel: float, device: str, max_frames: int | None):
    """Carve the gated frames (at most ``max_frames`` of them); returns (fps, cpu fps, n)."""
    over = {"mode": mode, "device": device}
    if mode == "reference":
        over["sonar_downsample"] = max(1, round(voxel / ds.acoustic.geometry.range_resolution))
    else:
        over["voxel_size"] = voxel
    cfg = CarveConfig.for_dataset_metadata(ds.metadata, **over)
    carver = cfg.setup()
    used = carver.select(ds.acoustic.poses())
    if max_frames is not None:
        used = used[:max_frames]
    # only the frames the gate keeps, so the carver's gate keeps them all again
    sub = AcousticPass(ds.acoustic.geometry, [ds.acoustic.frames[i] for i in used])
    c0 = time.process_time()
    res = carver.carve(sub)
    cpu = time.process_time() - c0
    return res.frames_per_second, res.frames_used / cpu, res.frames_used, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--max-frames", type=int, default=None, help="frames per run (default all)")
    ap.add_argument(
        "--quick", action="store_true", help="at most 200 frames per setting (40 / 10 at 1 cm)"
    )
    ap.add_argument(
        "--render-only", action="store_true", help="skip the carving benchmarks (renders only)"
    )
    args = ap.parse_args()

    t0 = time.perf_counter()
    ds = read_oasis(args.data, progress=True)
    print(
        f"loaded {len(ds.acoustic.frames)} sonar frames in {time.perf_counter() - t0:.1f} s "
        "(not counted below)"
    )

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows = []
    grid5 = None
    for device in devices if not args.render_only else []:
        for threads in [1, 2] if device == "cpu" else [None]:
            if threads:
                torch.set_num_threads(threads)
                cv2.setNumThreads(threads)  # the exact mode's host-side image ops
            for mode in ("exact", "reference"):
                for voxel in (0.05, 0.01):
                    limit = args.max_frames
                    slow = voxel < 0.03 and (device == "cpu" or mode == "reference")
                    if slow:
                        limit = min(limit or 10**9, 40 if args.quick else 150)
                    if args.quick:
                        limit = min(limit or 10**9, 10 if mode == "reference" and slow else 200)
                    fps, cpu_fps, n, res = carve_once(ds, mode, voxel, device, limit)
                    if mode == "exact" and voxel == 0.05 and grid5 is None and limit is None:
                        grid5 = res.grid
                    label = f"{device}" + (f" x{threads}" if threads else "")
                    rows.append(
                        (mode, f"{res.grid.voxel_size * 100:.2f} cm", label, n, fps, cpu_fps)
                    )
                    print(
                        f"  {mode:9s} {res.grid.voxel_size * 100:5.2f} cm  {label:7s} "
                        f"{n:4d} frames  {fps:9.1f} frames/s  ({cpu_fps:9.1f} per CPU-s)",
                        flush=True,
                    )
    torch.set_num_threads(2)
    cv2.setNumThreads(2)

    if grid5 is None:
        grid5 = carve_once(ds, "exact", 0.05, "cpu", None)[3].grid
    cam = ds.optical.camera.scaled(512, 384)
    poses = [f.pose for f in ds.optical.frames]
    for device in devices:
        for threads in [1, 2] if device == "cpu" else [None]:
            if threads:
                torch.set_num_threads(threads)
            r = DepthRenderer(grid5, cam, device=device)
            r.render(poses[0])
            times, cpu_times = [], []
            for i in range(12):  # every camera pose of the recording in turn
                if device == "cuda":
                    torch.cuda.synchronize()
                t1, c1 = time.perf_counter(), time.process_time()
                d = r.render(poses[i % len(poses)])
                if device == "cuda":
                    torch.cuda.synchronize()
                times.append(time.perf_counter() - t1)
                cpu_times.append(time.process_time() - c1)
            t1 = time.perf_counter()
            render_depth(grid5, cam, poses[0], device=device)
            once = time.perf_counter() - t1
            valid = float(torch.isfinite(d).float().mean())
            label = f"{device}" + (f" x{threads}" if threads else "")
            print(
                f"depth render 512x384 from the 5 cm grid on {label}: median "
                f"{np.median(times) * 1e3:.1f} ms per frame with a DepthRenderer "
                f"({np.median(cpu_times) * 1e3:.1f} ms CPU time, min {min(cpu_times) * 1e3:.1f}), "
                f"{once * 1e3:.1f} ms for a one-off render_depth ({valid:.0%} pixels hit)"
            )
    torch.set_num_threads(2)


if __name__ == "__main__":
    main()
