"""``sonar-mast3r evaluate``, ``sonar-mast3r benchmark turbidity`` and ``sonar-mast3r demo``."""

from __future__ import annotations

from pathlib import Path

import typer

from sonar_mast3r.errors import ConfigError

_FUSION_CONFIG_HELP = (
    "Fusion YAML or packaged preset (fusion, fusion_realtime_cpu, fusion_stereo); default: "
    "fusion_stereo with the stereo backend, else fusion. With the stereo backend its rectify "
    "size is set to the simulated camera's."
)
# the benchmark's methods (sonar_mast3r.eval.benchmark.METHODS; not imported here, to keep
# the CLI's start light)
_METHODS = "sonar-mast3r,acoustic-only,optical-only"


def register(app: typer.Typer) -> None:
    """Add ``evaluate``, ``benchmark`` (group) and ``demo`` to ``app``."""
    app.command("evaluate")(evaluate)
    bench = typer.Typer(
        help="Benchmarks on simulated data (see `benchmark turbidity --help`).",
        no_args_is_help=True,
    )
    bench.command("turbidity")(benchmark_turbidity)
    app.add_typer(bench, name="benchmark")
    app.command("demo")(demo)


def print_size_table(res, console=None) -> None:
    """Print an evaluation's object-size table (the paper's Table II layout) with rich."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = console or Console()
    if res.sizes is None or not res.sizes.rows:
        console.print("(no ground-truth objects)")
        return
    ntu = res.dataset.get("ntu")
    title = f"Object sizes: {res.method} on {res.dataset.get('name', '?')}"
    if ntu is not None:
        title += f" ({ntu} NTU)"
    t = Table(title=escape(title))
    for col in ("object", "measured [m]", "truth [m]", "error [m]", "error [%]"):
        t.add_column(escape(col), justify="left" if col == "object" else "right")
    for r in res.sizes.rows:
        if r.detected:
            t.add_row(
                r.name,
                f"{r.measured:.3f}",
                f"{r.truth:.3f}",
                f"{r.abs_error:+.3f}",
                f"{100 * r.rel_error:+.1f}",
            )
        else:
            t.add_row(r.name, "ND", f"{r.truth:.3f}", "", "")
    console.print(t)
    if not res.sizes.detected:
        console.print(f"no object detected (0/{len(res.sizes.rows)})")
    else:
        console.print(
            f"mean |error| [bold]{res.mean_size_error_pct:.1f}%[/] "
            f"({len(res.sizes.detected)}/{len(res.sizes.rows)} detected), "
            f"scale bias [bold]{res.scale_bias_pct:+.1f}%[/]"
        )
    if res.scene is not None:
        console.print(
            f"Chamfer-L1 {1000 * res.scene.chamfer_l1:.1f} mm, accuracy "
            f"{1000 * res.scene.accuracy.mean:.1f} mm, completeness "
            f"{1000 * res.scene.completeness.mean:.1f} mm, "
            f"F@2cm {res.scene.fscore.get('2cm', 0):.3f}"
        )


def evaluate(
    run_dir: Path = typer.Argument(
        ...,
        help="Output folder of `sonar-mast3r run` (reconstruction.ply, trajectory.tum, ...) "
        "or of `sonar-mast3r acoustic` (occupancy.npz).",
    ),
    gt: Path = typer.Option(..., "--gt", help="Dataset folder with ground truth (simulated)."),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Where metrics.json and the report go (default: RUN_DIR)."
    ),
    align: str = typer.Option(
        "auto",
        help="auto (run.json decides), none (metric, world frame) or sim3 (similarity "
        "alignment to GT first, for methods without metric scale).",
    ),
    report: bool = typer.Option(True, "--report/--no-report", help="Write report.md + PNGs."),
    spacing: float = typer.Option(0.0015, help="GT surface sample spacing in metres."),
) -> None:
    """Score a run against ground truth: accuracy, completeness, Chamfer, F-score at 1/2/5/10 cm,
    occupancy IoU, per-object sizes (Table II layout, mean error, scale bias) and keyframe
    ATE/RPE. Reads RUN_DIR and the dataset at --gt; writes metrics.json (schema in
    docs/evaluation.md) and report.md with recon_views.png and object_sizes.png."""
    from rich.console import Console

    from sonar_mast3r.eval.evaluate import EvalConfig, PreparedGroundTruth, evaluate_run
    from sonar_mast3r.eval.report import write_report
    from sonar_mast3r.eval.rundir import load_run
    from sonar_mast3r.io import load_dataset
    from sonar_mast3r.io.atomic import check_output_dir, staged_outputs

    if align not in ("auto", "none", "sim3"):
        raise ConfigError(f"--align must be auto, none or sim3, not {align!r}")
    if not 0 < spacing < float("inf"):
        raise ConfigError(f"--spacing must be a positive length in metres, got {spacing}")
    out = check_output_dir(out or run_dir)
    console = Console()
    run = load_run(run_dir)
    with console.status("loading dataset and sampling the ground-truth surface"):
        ds = load_dataset(gt)
        prepared = PreparedGroundTruth.from_dataset(ds, EvalConfig(surface_spacing=spacing))
    with console.status("scoring"):
        res = evaluate_run(run, ds, prepared=prepared, alignment=None if align == "auto" else align)
    with staged_outputs(out) as stage:  # metrics and report replace earlier ones together
        res.write(stage("metrics.json"))
        if report:
            path = write_report(res, ds.ground_truth.objects, out, stage=stage)
    print_size_table(res, console)
    if report:
        console.print(f"report: {path}", markup=False)
    console.print(f"metrics: {out / 'metrics.json'}", markup=False)


def benchmark_turbidity(
    out: Path = typer.Option(..., "--out", "-o", help="Folder for datasets, runs and the table."),
    backend: str = typer.Option("stereo", help="Pointmap backend: stereo or mast3r."),
    checkpoint: Path | None = typer.Option(None, help="MASt3R weights (with --backend mast3r)."),
    stereo_config: str | None = typer.Option(
        None,
        help="Stereo backend YAML or preset (stereo, stereo_fast, stereo_turbid; "
        "with --backend stereo).",
    ),
    config: str | None = typer.Option(None, "--config", help=_FUSION_CONFIG_HELP),
    seed: list[int] = typer.Option(
        [0],
        help="Simulator seed; repeat it (--seed 0 --seed 1 --seed 2) for one benchmark per "
        "seed in DIR/seed-S/ and a summary over them in DIR/summary.md.",
    ),
    presets: str = typer.Option("ABCDEFGH", help="Turbidity presets to run (letters A..H)."),
    methods: str = typer.Option(
        _METHODS, help="Comma-separated methods to run (a subset of the default)."
    ),
    quick: bool = typer.Option(
        False, "--quick", help="Small scene (3 objects, short passes) for a fast check."
    ),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
) -> None:
    """Simulate presets A..H (geometry once, turbidity re-shaded), run Sonar-MASt3R and the
    acoustic-only and optical-only baselines on each, evaluate them, and write
    turbidity.md / turbidity.json (per preset and method: mean object-size error, scale bias,
    Chamfer, completeness, reconstruction produced) and turbidity.png (error against NTU).
    With several seeds: one such benchmark per seed, and summary.md / summary.json /
    summary.png with the mean and range over the seeds and the means over presets A-D and
    E-H."""
    from sonar_mast3r.eval.benchmark import (
        METHODS,
        BenchmarkConfig,
        run_turbidity_benchmark,
        run_turbidity_seeds,
    )

    if backend not in ("stereo", "mast3r"):
        raise ConfigError(f"--backend must be stereo or mast3r, not {backend!r}")
    letters = tuple(dict.fromkeys(presets.upper()))  # each once, in the order given
    bad = set(letters) - set("ABCDEFGH")
    if bad or not letters:
        raise ConfigError(f"--presets: unknown letters {sorted(bad) or repr(presets)} (use A..H)")
    chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
    unknown = [m for m in chosen if m not in METHODS]
    if unknown or not chosen:
        raise ConfigError(f"--methods: unknown {unknown or methods!r} (use {', '.join(METHODS)})")
    if len(set(seed)) != len(seed):
        raise ConfigError(f"--seed: each seed once, got {seed}")
    cfg = BenchmarkConfig(
        backend=backend,
        checkpoint=checkpoint,
        stereo_config=stereo_config,
        fusion_preset=config,
        seed=seed[0],
        presets=letters,
        methods=chosen,
        quick=quick,
        device=device,
    )
    if len(seed) == 1:
        run_turbidity_benchmark(cfg, out)
    else:
        run_turbidity_seeds(cfg, list(seed), out)


def demo(
    out: Path = typer.Option(Path("demo-output"), "--out", "-o", help="Output folder."),
    backend: str = typer.Option(
        "auto", help="auto (MASt3R if a checkpoint is configured, else stereo), stereo, mast3r."
    ),
    checkpoint: Path | None = typer.Option(
        None, help="MASt3R weights (default: $SONAR_MAST3R_CHECKPOINT when set)."
    ),
    stereo_config: str | None = typer.Option(
        None,
        help="Stereo backend YAML or preset (stereo, stereo_fast, stereo_turbid; default: stereo).",
    ),
    config: str | None = typer.Option(None, "--config", help=_FUSION_CONFIG_HELP),
    ntu: float = typer.Option(2.61, min=0.0, help="Turbidity of the simulated water (preset C)."),
    seed: int = typer.Option(0, help="Simulator seed."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    reuse_dataset: bool = typer.Option(
        False, "--reuse-dataset", help="Load OUT/dataset if it exists instead of simulating."
    ),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Record run/recording.rrd (rerun)."),
) -> None:
    """The whole job on an embedded default: simulate a small tank scene, carve the acoustic
    grid, run the fusion (classical stereo backend unless a MASt3R checkpoint is configured),
    evaluate against ground truth and print the object-size table. Writes to --out:
    dataset/, acoustic/, run/ (reconstruction.ply, keyframes.npz, trajectory.tum, recording.rrd),
    metrics.json, report.md and PNG figures."""
    from sonar_mast3r.eval.demo import DemoConfig, run_demo

    if backend not in ("auto", "stereo", "mast3r"):
        raise ConfigError(f"--backend must be auto, stereo or mast3r, not {backend!r}")
    run_demo(
        DemoConfig(
            backend=backend,
            checkpoint=checkpoint,
            stereo_config=stereo_config,
            fusion_preset=config,
            ntu=ntu,
            seed=seed,
            device=device,
            reuse_dataset=reuse_dataset,
            rrd=rrd,
        ),
        out,
    )
