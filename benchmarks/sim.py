"""Simulator speed: scene build, sonar pings, camera frames, re-shading per turbidity level,
ground truth and writing, for the spec's target (300 sonar + 300 camera frames at 512x384 in
<= 3 minutes on 2 cores).

Prints wall seconds and CPU seconds of this process for every stage (CPU seconds stay
meaningful when other jobs share the machine), then the projected total.

    python benchmarks/sim.py [--sonar-frames 300] [--camera-frames 300] [--resolution 512x384]
                             [--levels 8] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sonar_mast3r.sim import PRESET_NTU, load_config
from sonar_mast3r.sim.simulate import Simulator, _write


class Clock:
    def __init__(self) -> None:
        self.rows: list[tuple[str, float, float, int]] = []

    def __call__(self, name: str, fn, n: int = 1):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        self.rows.append((name, time.perf_counter() - w, time.process_time() - c, n))
        return out

    def report(self) -> None:
        print(f"{'stage':38s} {'wall s':>8s} {'cpu s':>8s} {'per item':>12s}")
        for name, w, c, n in self.rows:
            per = f"{1000 * w / n:8.1f} ms" if n > 1 else ""
            print(f"{name:38s} {w:8.2f} {c:8.2f} {per:>12s}")
        tw = sum(r[1] for r in self.rows)
        tc = sum(r[2] for r in self.rows)
        print(f"{'total':38s} {tw:8.2f} {tc:8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sonar-frames", type=int, default=300)
    ap.add_argument("--camera-frames", type=int, default=300)
    ap.add_argument("--resolution", default="512x384")
    ap.add_argument("--levels", type=int, default=8, help="turbidity levels for the sweep part")
    ap.add_argument("--out", type=Path, default=None, help="also time writing (native format)")
    a = ap.parse_args()
    w, h = (int(v) for v in a.resolution.lower().split("x"))
    cfg = load_config(
        None,
        **{
            "sonar_frames": a.sonar_frames,
            "camera_frames": a.camera_frames,
            "camera.width": w,
            "camera.height": h,
        },
    )
    sim = Simulator(cfg)
    clk = Clock()
    clk("scene (meshes, floor, textures)", lambda: sim.scene)
    clk("BVH + renderers", lambda: (sim.caster, sim.sonar_renderer, sim.camera_renderer))
    clk("trajectories + poses", lambda: (sim.sonar_poses, sim.camera_poses))
    acoustic = clk(f"sonar pings x{a.sonar_frames}", sim.acoustic_pass, a.sonar_frames)
    optical = clk(
        f"camera frames x{a.camera_frames} (1 level)",
        lambda: sim.optical_passes([cfg.water.ntu]),
        a.camera_frames,
    )
    gt = clk("ground truth (occupancy, objects)", sim.ground_truth)
    if a.out is not None:
        from sonar_mast3r.io.dataset import Calibration, Dataset

        ds = Dataset(
            root=Path("."),
            name="bench",
            acoustic=acoustic,
            optical=optical[0],
            calibration=Calibration(),
            ground_truth=gt,
            metadata=sim.metadata(0.5, "A"),
        )
        clk("write native", lambda: _write(ds, a.out, True, False))
    clk.report()
    single = sum(r[1] for r in clk.rows)
    print(
        f"\none dataset ({a.sonar_frames} sonar + {a.camera_frames} camera at {w}x{h}): "
        f"{single:.1f} s wall, {sum(r[2] for r in clk.rows):.1f} s cpu (target <= 180 s)"
    )

    # turbidity sweep: geometry once, shading per level, on a short stretch of frames
    n = min(20, a.camera_frames)
    sweep = load_config(
        None, **{"camera_frames": n, "sonar_frames": 0, "camera.width": w, "camera.height": h}
    )
    s2 = Simulator(sweep)
    s2.camera_renderer  # noqa: B018 - build outside the timing
    levels = list(PRESET_NTU.values())[: a.levels]
    for ntu in levels:
        s2.camera_renderer.medium(ntu)  # LUTs outside the timing (once per level)
    c2 = Clock()
    c2("camera 1 level", lambda: s2.optical_passes(levels[:1]), n)
    c2(f"camera {len(levels)} levels (shared casts)", lambda: s2.optical_passes(levels), n)
    c2.report()
    one, many = c2.rows[0][1], c2.rows[1][1]
    print(
        f"\nper frame: {1000 * one / n:.0f} ms for one level, {1000 * many / n:.0f} ms for "
        f"{len(levels)} levels ({1000 * (many - one) / max(len(levels) - 1, 1) / n:.0f} ms per "
        "extra level)"
    )


if __name__ == "__main__":
    with tempfile.TemporaryDirectory():
        main()
