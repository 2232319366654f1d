"""``sonar-mast3r benchmark turbidity``: presets A..H, three methods, one table, one plot.

One geometry and trajectory pair is simulated and its camera pass re-shaded at every preset
(:func:`sonar_mast3r.sim.simulate_turbidity_sweep`); the acoustic grid is carved once (the sonar
does not see turbidity, spec-simulator §4.9). Per preset: Sonar-MASt3R
(:func:`sonar_mast3r.eval.demo.run_fusion`), the acoustic-only and the optical-only baselines,
each scored by :func:`sonar_mast3r.eval.evaluate.evaluate_run` against the shared ground truth.

With several simulator seeds (:func:`run_turbidity_seeds`) each seed is one such benchmark in
its own folder, and :func:`summarize_seeds` condenses them: per preset and method the mean and
the range over the seeds, and per method the mean over the runs of the preset groups A-D and
E-H (the issue's targets are stated on those groups). A single seed moves a preset's size
error by 10 points either way, so claims are made on several.
"""

from __future__ import annotations

import copy
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from sonar_mast3r.eval.evaluate import EvalResult

METHODS = ("sonar-mast3r", "acoustic-only", "optical-only")


class BenchmarkConfig(BaseModel):
    """What the turbidity benchmark simulates and runs."""

    backend: Literal["stereo", "mast3r"] = "stereo"
    checkpoint: Path | None = None
    stereo_config: str | None = Field(
        None, description="stereo backend YAML or preset name (None: the packaged stereo.yaml)"
    )
    fusion_preset: str | None = Field(
        None,
        description="fusion YAML or preset name (None: fusion_stereo for stereo, fusion for "
        "MASt3R)",
    )
    seed: int = 0
    presets: tuple[str, ...] = tuple("ABCDEFGH")
    quick: bool = Field(False, description="the demo's scene (3 objects, 3 Hz camera)")
    device: str = "auto"
    camera_rate_hz: float = Field(2.0, gt=0, description="camera rate of the full benchmark")
    sonar_frames: int = Field(200, gt=0)
    methods: tuple[str, ...] = METHODS
    optical_only_stride: int = Field(1, ge=1)


@dataclass
class Row:
    """One line of the turbidity table."""

    preset: str
    ntu: float
    method: str
    produced: bool
    n_detected: int
    n_objects: int
    mean_size_error_pct: float | None
    scale_bias_pct: float | None
    chamfer_mm: float | None
    completeness_objects_mm: float | None
    fscore_2cm_objects: float | None
    seconds: float
    note: str = ""
    objects: dict[str, float | None] = field(default_factory=dict)
    """Signed size error [%] per ground-truth object (None: not detected or no map)."""


def _f(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def row_of(preset: str, ntu: float, res: EvalResult, seconds: float, note: str = "") -> Row:
    """Summarise an evaluation as a table row."""
    sizes = res.sizes
    obj = res.objects_surface
    return Row(
        preset,
        float(ntu),
        res.method,
        bool(res.produced),
        len(sizes.detected) if sizes else 0,
        len(sizes.rows) if sizes else 0,
        _f(res.mean_size_error_pct) if res.produced else None,
        _f(res.scale_bias_pct) if res.produced else None,
        _f(1000 * res.scene.chamfer_l1) if res.scene else None,
        _f(1000 * obj.completeness.mean) if obj else None,
        _f(obj.fscore.get("2cm")) if obj else None,
        round(seconds, 1),
        note,
        {
            r.name: _f(100 * r.rel_error) if res.produced and r.detected else None
            for r in (sizes.rows if sizes else [])
        },
    )


def table_markdown(rows: list[Row]) -> str:
    """The benchmark table (one row per preset and method)."""

    def fmt(x, spec):
        return "–" if x is None else format(x, spec)

    lines = [
        "| preset | NTU | method | reconstruction | objects detected | mean size error [%] | "
        "scale bias [%] | Chamfer-L1 [mm] | completeness (objects) [mm] | F@2cm (objects) |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.preset} | {r.ntu:g} | {r.method} | {'yes' if r.produced else 'no'} | "
            f"{r.n_detected}/{r.n_objects} | {fmt(r.mean_size_error_pct, '.1f')} | "
            f"{fmt(r.scale_bias_pct, '+.1f')} | {fmt(r.chamfer_mm, '.1f')} | "
            f"{fmt(r.completeness_objects_mm, '.1f')} | {fmt(r.fscore_2cm_objects, '.3f')} |"
        )
    return "\n".join(lines)


def run_turbidity_benchmark(cfg: BenchmarkConfig, out: str | Path) -> list[Row]:
    """Run the benchmark into ``out``; returns the table rows (also written to disk)."""
    from rich.console import Console

    from sonar_mast3r.acoustic.carve import carve
    from sonar_mast3r.eval.baselines import acoustic_only
    from sonar_mast3r.eval.demo import (
        DemoConfig,
        carve_config,
        check_fusion_config,
        check_stereo_config,
        fusion_config_file,
        make_backend,
        run_fusion,
        sim_config,
    )
    from sonar_mast3r.eval.evaluate import (
        EvalConfig,
        PreparedGroundTruth,
        evaluate_points,
        evaluate_run,
    )
    from sonar_mast3r.eval.optical_only import OpticalOnlyConfig, optical_only
    from sonar_mast3r.eval.report import plot_turbidity, write_report
    from sonar_mast3r.eval.rundir import load_run
    from sonar_mast3r.fusion.config import load_fusion_config
    from sonar_mast3r.io.atomic import write_json, write_text
    from sonar_mast3r.runtime import resolve_device
    from sonar_mast3r.sim import PRESET_NTU, simulate_turbidity_sweep

    console = Console()
    out = Path(out)
    check_stereo_config(cfg.backend, cfg.stereo_config)
    recorded = effective_config(cfg)  # what turbidity.json says was run
    fusion_preset = recorded.fusion_preset
    check_fusion_config(fusion_preset)
    device = resolve_device(cfg.device)  # a bad device fails before anything is written
    out.mkdir(parents=True, exist_ok=True)
    if cfg.quick:
        base = sim_config(DemoConfig(seed=cfg.seed))
    else:
        from sonar_mast3r.sim import load_config

        base = load_config(
            "tiny",
            **{
                "seed": cfg.seed,
                "camera_frames": None,
                "sonar_frames": cfg.sonar_frames,
                "timing.rate_hz": cfg.camera_rate_hz,
            },
        )
    console.rule(f"[bold]simulating presets {''.join(cfg.presets)}")
    t0 = time.perf_counter()
    datasets = simulate_turbidity_sweep(
        base, list(cfg.presets), out / "datasets", overwrite=True, progress=True
    )
    console.print(f"simulated in {time.perf_counter() - t0:.0f} s")
    first = datasets[cfg.presets[0]]
    console.rule("[bold]acoustic grid (once: the sonar does not see turbidity)")
    carved = carve(first.acoustic, carve_config(device), progress=True)
    grid = carved.grid
    grid.save(out / "occupancy.npz")
    prepared = PreparedGroundTruth.from_dataset(first, EvalConfig())
    cam = first.optical.camera
    fusion_file = fusion_config_file(out, cfg.backend, fusion_preset, cam.width, cam.height)
    rows: list[Row] = []
    acoustic_res: EvalResult | None = None
    acoustic_first = ""
    for p in cfg.presets:
        ds = datasets[p]
        ntu = float(ds.metadata.get("ntu", PRESET_NTU[p]))
        for method in cfg.methods:
            console.rule(f"[bold]{p} ({ntu:g} NTU): {method}")
            run_dir = out / "runs" / p / method
            t = time.perf_counter()
            note = ""
            try:
                if method == "sonar-mast3r":
                    run_fusion(
                        ds,
                        out / "occupancy.npz",
                        run_dir,
                        backend=cfg.backend,
                        checkpoint=cfg.checkpoint,
                        device=device,
                        stereo_config=cfg.stereo_config,
                        fusion_preset=fusion_file,
                    )
                    res = evaluate_run(load_run(run_dir), ds, prepared=prepared)
                elif method == "acoustic-only":
                    acoustic_only(grid, ds.optical, run_dir)
                    if acoustic_res is None:
                        acoustic_res = evaluate_run(load_run(run_dir), ds, prepared=prepared)
                        acoustic_first = p
                    else:  # same grid, same GT: only the colours differ, not one metric
                        note = f"scored once, at {acoustic_first}: the sonar does not see turbidity"
                    res = copy.deepcopy(acoustic_res)
                else:
                    model = make_backend(cfg.backend, cfg.checkpoint, device, cfg.stereo_config)
                    info = optical_only(
                        ds.optical.frames,
                        ds.optical.camera,
                        model,
                        run_dir,
                        OpticalOnlyConfig(
                            fusion=load_fusion_config(fusion_file),
                            frame_stride=cfg.optical_only_stride,
                        ),
                        progress=True,
                        device=device,
                    )
                    if info["produced"]:
                        res = evaluate_run(load_run(run_dir), ds, prepared=prepared)
                    else:
                        res = evaluate_points(None, prepared, method="optical-only")
                        note = f"tracking never produced a map ({info['modes']})"
            except Exception as exc:  # one failing method must not stop the sweep; say so
                console.print(f"[red]{method} failed at {p}: {exc}")
                (run_dir).mkdir(parents=True, exist_ok=True)
                write_text(run_dir / "error.txt", traceback.format_exc())
                res = evaluate_points(None, prepared, method=method)
                note = f"error: {type(exc).__name__}: {exc}"[:200]
            res.dataset = {"name": ds.name, "ntu": ntu, "preset": p}
            res.write(run_dir / "metrics.json")
            if res.produced:
                write_report(res, ds.ground_truth.objects, run_dir)
            row = row_of(p, ntu, res, time.perf_counter() - t, note)
            rows.append(row)
            console.print(
                f"{method}: produced={row.produced} size error="
                f"{row.mean_size_error_pct} % bias={row.scale_bias_pct} % "
                f"chamfer={row.chamfer_mm} mm ({row.seconds:.0f} s)"
            )
            write_json(
                out / "turbidity.json",
                {"config": recorded.model_dump(mode="json"), "rows": [asdict(r) for r in rows]},
            )
    series: dict[str, list] = {}
    for r in rows:
        chamfer = None if r.chamfer_mm is None else r.chamfer_mm / 1000
        series.setdefault(r.method, []).append((r.ntu, r.mean_size_error_pct, chamfer))
    plot_turbidity(series, out / "turbidity.png")
    _publish(
        out / "turbidity", "Turbidity benchmark", cfg, f"seed {cfg.seed}", table_markdown(rows)
    )
    return rows


def effective_config(cfg: BenchmarkConfig) -> BenchmarkConfig:
    """``cfg`` with what it leaves to defaults filled in: the fusion preset, and for
    ``quick`` the demo scene's camera rate and ping count (the full scene's fields say 2 Hz,
    200 pings)."""
    from sonar_mast3r.eval.demo import DemoConfig, default_fusion_preset

    update: dict = {"fusion_preset": cfg.fusion_preset or default_fusion_preset(cfg.backend)}
    if cfg.quick:
        demo = DemoConfig()
        update |= {"camera_rate_hz": demo.camera_rate_hz, "sonar_frames": demo.sonar_frames}
    return cfg.model_copy(update=update)


def _publish(stem: Path, title: str, cfg: BenchmarkConfig, seeds: str, table: str) -> None:
    """Write ``stem.md`` (title, set-up line, table, the ``stem.png`` plot) and print it."""
    from rich.console import Console

    from sonar_mast3r.eval.demo import DemoConfig
    from sonar_mast3r.io.atomic import write_text

    scene = (
        f"demo ({len(DemoConfig().objects)} objects, {DemoConfig().camera_rate_hz:g} Hz camera)"
        if cfg.quick
        else f"10 objects, {cfg.camera_rate_hz:g} Hz camera"
    )
    backend = cfg.backend + (f" ({cfg.stereo_config})" if cfg.stereo_config else "")
    md = [f"# {title}", "", f"Backend: {backend}; {seeds}; scene: {scene}.", "", table, ""]
    md += [f"![error against turbidity]({stem.name}.png)", ""]
    write_text(stem.with_suffix(".md"), "\n".join(md))
    console = Console()
    console.print(table, markup=False, soft_wrap=True)
    console.print(f"wrote {stem.with_suffix('.md')}, {stem.with_suffix('.png')}")


# The size targets (README, docs/evaluation.md) are stated on these groups of presets.
PRESET_GROUPS: dict[str, str] = {"A-D": "ABCD", "E-H": "EFGH"}


@dataclass
class Spread:
    """Mean, minimum and maximum of one figure over seeds (or runs)."""

    mean: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, values: list[float | None]) -> Spread | None:
        v = [x for x in values if x is not None]
        return cls(float(np.mean(v)), float(min(v)), float(max(v)), len(v)) if v else None


@dataclass
class SeedRow:
    """One preset and method over several simulator seeds."""

    preset: str
    ntu: float
    method: str
    seeds: list[int]
    produced: int
    """Seeds that gave a reconstruction."""
    detected: int
    """Objects detected, summed over the seeds."""
    objects_total: int
    size_error_pct: Spread | None
    """Mean |object-size error| [%] over the seeds that gave a reconstruction."""
    scale_bias_pct: Spread | None
    chamfer_mm: Spread | None
    per_seed: dict[int, tuple[float | None, float | None]]
    """Seed -> (mean size error [%], Chamfer-L1 [mm]); None where there was no map."""
    objects: dict[str, Spread | None]
    """Object -> signed size error [%] over the seeds where it was detected."""


def summarize_seeds(rows_by_seed: dict[int, list[Row]]) -> list[SeedRow]:
    """Condense per-seed benchmark tables into one row per (preset, method).

    Rows keep the order of their first appearance; a (preset, method) that some seeds did not
    run counts only the seeds that did. NTU is the first seed's (the presets fix it).
    """
    groups: dict[tuple[str, str], list[tuple[int, Row]]] = {}
    for seed, rows in rows_by_seed.items():
        for r in rows:
            groups.setdefault((r.preset, r.method), []).append((seed, r))
    out = []
    for (preset, method), runs in groups.items():
        made = [r for _, r in runs if r.produced]
        names = list(dict.fromkeys(k for _, r in runs for k in r.objects))
        out.append(
            SeedRow(
                preset=preset,
                ntu=runs[0][1].ntu,
                method=method,
                seeds=[s for s, _ in runs],
                produced=len(made),
                detected=sum(r.n_detected for _, r in runs),
                objects_total=sum(r.n_objects for _, r in runs),
                size_error_pct=Spread.of([r.mean_size_error_pct for r in made]),
                scale_bias_pct=Spread.of([r.scale_bias_pct for r in made]),
                chamfer_mm=Spread.of([r.chamfer_mm for r in made]),
                per_seed={s: (r.mean_size_error_pct, r.chamfer_mm) for s, r in runs},
                objects={n: Spread.of([r.objects.get(n) for _, r in runs]) for n in names},
            )
        )
    return out


def group_means(
    stats: list[SeedRow], groups: dict[str, str] | None = None
) -> dict[str, dict[str, dict[str, float | int | None]]]:
    """Per method and preset group: the mean size error and Chamfer over all its runs.

    A run is one (preset, seed); runs without a reconstruction are counted, not averaged
    (``runs`` against ``with_map``), and a map that detected no object has no size error
    (``with_sizes``: the runs the size mean is over). Returns ``{method: {group: {"runs",
    "with_map", "with_sizes", "size_error_pct", "chamfer_mm"}}}``, groups without any run of
    the method left out.
    """
    groups = PRESET_GROUPS if groups is None else groups
    runs: dict[tuple[str, str], list[tuple[float | None, float | None]]] = {}
    for st in stats:
        for name, letters in groups.items():
            if st.preset in letters:
                runs.setdefault((st.method, name), []).extend(st.per_seed.values())
    out: dict[str, dict[str, dict[str, float | int | None]]] = {}
    for (method, name), vals in runs.items():
        sizes = [v[0] for v in vals if v[0] is not None]
        chamfers = [v[1] for v in vals if v[1] is not None]
        out.setdefault(method, {})[name] = {
            "runs": len(vals),
            "with_map": sum(v != (None, None) for v in vals),
            "with_sizes": len(sizes),
            "size_error_pct": float(np.mean(sizes)) if sizes else None,
            "chamfer_mm": float(np.mean(chamfers)) if chamfers else None,
        }
    return out


def seeds_markdown(stats: list[SeedRow], groups: dict[str, str] | None = None) -> str:
    """The multi-seed summary: the group means, then one row per preset and method."""

    def sp(x: Spread | None, spec: str) -> str:
        if x is None:
            return "–"
        return f"{format(x.mean, spec)} ({format(x.min, spec)}..{format(x.max, spec)})"

    def fmt(x, spec):
        return "–" if x is None else format(x, spec)

    seeds = sorted({s for st in stats for s in st.seeds})
    lines = [
        "| method | presets | runs | with a map | with sizes | mean size error [%] | "
        "mean Chamfer-L1 [mm] |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for method, per_group in group_means(stats, groups).items():
        for name, g in per_group.items():
            lines.append(
                f"| {method} | {name} | {g['runs']} | {g['with_map']} | {g['with_sizes']} | "
                f"{fmt(g['size_error_pct'], '.1f')} | {fmt(g['chamfer_mm'], '.1f')} |"
            )
    lines += [
        "",
        "Per preset: the mean over the seeds with a map (minimum..maximum); per seed: size "
        "error / Chamfer.",
        "",
        "| preset | NTU | method | maps | objects detected | size error [%] | scale bias [%] | "
        "Chamfer-L1 [mm] | " + " | ".join(f"seed {s}" for s in seeds) + " |",
        "|---|---:|---|---:|---:|---:|---:|---:|" + "---|" * len(seeds),
    ]
    for st in stats:
        cells = []
        for s in seeds:
            if s not in st.per_seed:
                cells.append("")
                continue
            size, chamfer = st.per_seed[s]
            cells.append(
                "no map"
                if size is None and chamfer is None
                else f"{fmt(size, '.1f')} / {fmt(chamfer, '.1f')}"
            )
        lines.append(
            f"| {st.preset} | {st.ntu:g} | {st.method} | {st.produced}/{len(st.seeds)} | "
            f"{st.detected}/{st.objects_total} | {sp(st.size_error_pct, '.1f')} | "
            f"{sp(st.scale_bias_pct, '+.1f')} | {sp(st.chamfer_mm, '.1f')} | "
            + " | ".join(cells)
            + " |"
        )
    names = list(dict.fromkeys(n for st in stats for n in st.objects))
    if names:
        lines += [
            "",
            "Signed size error per object [%], mean over the seeds where it was detected "
            "(minimum..maximum):",
            "",
            "| preset | method | " + " | ".join(names) + " |",
            "|---|---|" + "---:|" * len(names),
        ]
        for st in stats:
            if st.produced:
                lines.append(
                    f"| {st.preset} | {st.method} | "
                    + " | ".join(sp(st.objects.get(n), "+.1f") for n in names)
                    + " |"
                )
    return "\n".join(lines)


def run_turbidity_seeds(cfg: BenchmarkConfig, seeds: list[int], out: str | Path) -> list[SeedRow]:
    """The benchmark once per seed into ``out/seed-<S>/``, then ``out/summary.md``,
    ``out/summary.json`` and ``out/summary.png`` over the seeds."""
    from rich.console import Console

    from sonar_mast3r.eval.report import plot_turbidity
    from sonar_mast3r.io.atomic import write_json

    if not seeds:
        raise ValueError("run_turbidity_seeds: no seeds")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"run_turbidity_seeds: seeds repeat: {seeds}")
    out = Path(out)
    console = Console()
    rows_by_seed: dict[int, list[Row]] = {}
    for seed in seeds:
        console.rule(f"[bold]seed {seed}")
        rows_by_seed[seed] = run_turbidity_benchmark(
            cfg.model_copy(update={"seed": seed}), out / f"seed-{seed}"
        )
        stats = summarize_seeds(rows_by_seed)  # after every seed: a cut-off sweep keeps its part
        write_json(
            out / "summary.json",
            {
                "config": effective_config(cfg).model_dump(mode="json", exclude={"seed"}),
                "seeds": list(rows_by_seed),
                "groups": group_means(stats),
                "rows": [asdict(st) for st in stats],
            },
        )
    series: dict[str, list] = {}
    bands: dict[str, list] = {}
    for st in stats:
        c = st.chamfer_mm
        e = st.size_error_pct
        series.setdefault(st.method, []).append(
            (st.ntu, e.mean if e else None, c.mean / 1000 if c else None)
        )
        bands.setdefault(st.method, []).append(
            (
                st.ntu,
                (e.min, e.max) if e else None,
                (c.min / 1000, c.max / 1000) if c else None,
            )
        )
    plot_turbidity(
        series,
        out / "summary.png",
        title=f"Mean over seeds {', '.join(map(str, seeds))} (band: minimum..maximum)",
        bands=bands,
    )
    listed = ", ".join(map(str, seeds))
    _publish(
        out / "summary",
        "Turbidity benchmark over seeds",
        cfg,
        f"seeds {listed} (each seed's own table in `seed-<S>/`)",
        seeds_markdown(stats),
    )
    return stats
