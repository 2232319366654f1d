"""Speed of our MASt3R network: full-size ViT-L/512 with random weights (no checkpoint needed).

Measures, for a 512x384 pair (batch 1, both views 512 wide x 384 high):

* ``encode``: encoder on one image;
* ``decode``: decoders + both heads for one direction (from cached encodings);
* ``pair``: a full asymmetric ``forward_pair`` (both images encoded in one batch);
* ``track``: the MASt3R-SLAM tracking step: encode the new frame, decode it against a
  keyframe whose encoding is cached;
* ``symmetric``: two decoder passes from cached encodings (a backend edge).

Each figure is the median of ``--runs`` timed runs after ``--warmup`` untimed ones, as wall
time and as process CPU time (all threads; less sensitive to other jobs on a shared host), with
the 1-minute load average. CPU: ``python benchmarks/mast3r.py --threads 1,2`` sweeps thread
counts. GPU: ``--device cuda --dtype bf16 [--compile]``
(the target for ``track`` on an H100 is <= 30 ms). Reference anchor (spec-mast3r-model.md
§14): ~14 s per pair on a 2-core Xeon in float32.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
from collections.abc import Callable

import torch

from sonar_mast3r.models.mast3r import Mast3rBackend, Mast3rConfig, Mast3rNet
from sonar_mast3r.runtime import resolve_device


def random_model(device: torch.device, seed: int = 0) -> Mast3rNet:
    """Official-size network with cheap random weights (N(0, 0.02) weights, zero biases)."""
    with torch.device("meta"):
        net = Mast3rNet(Mast3rConfig.official())
    net = net.to_empty(device=device)
    gen = torch.Generator(device=device).manual_seed(seed)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("bias"):
                p.zero_()
            elif p.ndim == 1:  # LayerNorm scales
                p.fill_(1.0)
            else:
                p.normal_(0.0, 0.02, generator=gen)
    return net.eval().requires_grad_(False)


def timed(fn: Callable[[], object], runs: int, warmup: int, sync: Callable[[], None]) -> dict:
    for _ in range(warmup):
        fn()
        sync()
    times, cpu, load = [], [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        load.append(os.getloadavg()[0])
    # Process CPU time (all threads) is less sensitive to other load on a shared host than
    # wall time; on an idle machine wall ~ cpu / threads.
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "cpu_s": statistics.median(cpu),
        "cpu_min_s": min(cpu),
        "load_1min": statistics.median(load),
        "runs": times,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"])
    ap.add_argument("--compile", action="store_true", help="torch.compile encoder and decoder")
    ap.add_argument(
        "--threads",
        default="0",
        help="torch thread counts to sweep, comma-separated, e.g. 1,2 (0: leave the default)",
    )
    ap.add_argument(
        "--channels-last",
        choices=["auto", "on", "off"],
        default="auto",
        help="DPT memory layout (auto: on for CPU)",
    )
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument(
        "--only", default="encode,decode,pair,track,symmetric", help="comma-separated measures"
    )
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()

    thread_counts = [int(t) for t in args.threads.split(",")]
    dev = resolve_device(args.device)
    t0 = time.perf_counter()
    net = random_model(dev)
    build_s = time.perf_counter() - t0
    cl = {"auto": None, "on": True, "off": False}[args.channels_last]
    be = Mast3rBackend(net, device=dev, dtype=args.dtype, channels_last=cl)
    if args.compile:
        net.encode = torch.compile(net.encode, dynamic=False)  # type: ignore[method-assign]
        net.decode = torch.compile(net.decode, dynamic=False)  # type: ignore[method-assign]
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    g = torch.Generator().manual_seed(1)
    shape = (1, 3, args.height, args.width)
    img1 = (torch.rand(shape, generator=g) * 2 - 1).to(dev)
    img2 = (torch.rand(shape, generator=g) * 2 - 1).to(dev)
    key = be.encode(img2)
    frame = be.encode(img1)

    measures: dict[str, Callable[[], object]] = {
        "encode": lambda: be.encode(img1),
        "decode": lambda: be.predict_encoded(frame, key),
        "pair": lambda: be.predict(img1, img2),
        "track": lambda: be.predict_encoded(be.encode(img1), key),
        "symmetric": lambda: (be.predict_encoded(frame, key), be.predict_encoded(key, frame)),
    }
    results: dict = {
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "cpu_count": os.cpu_count(),
        "dtype": args.dtype,
        "compile": args.compile,
        "channels_last": net.downstream_head1.dpt.memory_format == torch.channels_last,
        "size_wh": [args.width, args.height],
        "torch": torch.__version__,
        "build_s": build_s,
        "by_threads": {},
    }
    rows = []
    for nt in thread_counts:
        if nt:
            torch.set_num_threads(nt)
        nt = torch.get_num_threads()
        per = results["by_threads"].setdefault(str(nt), {})
        for name in args.only.split(","):
            r = timed(measures[name], args.runs, args.warmup, sync)
            per[name] = r
            rows.append((nt, name, r))
            print(
                f"threads {nt} {name:>10}: wall median {r['median_s']:.2f} s "
                f"(min {r['min_s']:.2f}), process CPU {r['cpu_s']:.2f} s "
                f"(min {r['cpu_min_s']:.2f}), load {r['load_1min']:.1f}",
                flush=True,
            )
    results["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if dev.type == "cuda":
        results["peak_cuda_mib"] = torch.cuda.max_memory_allocated(dev) / 2**20
    print(f"\n{args.width}x{args.height}, {args.dtype}, compile={args.compile}, {dev}")
    print("| threads | measure | wall median (s) | wall min (s) | process CPU (s) | load |")
    print("|---|---|---|---|---|---|")
    for nt, name, r in rows:
        print(
            f"| {nt} | {name} | {r['median_s']:.2f} | {r['min_s']:.2f} | {r['cpu_s']:.2f} "
            f"| {r['load_1min']:.1f} |"
        )
    print(f"peak RSS {results['peak_rss_mib']:.0f} MiB; reference anchor ~14 s wall per pair")
    if args.json:
        from sonar_mast3r.io.atomic import write_json

        write_json(args.json, results)


if __name__ == "__main__":
    main()
