"""Markdown reports with PNG figures (matplotlib, headless Agg backend).

* :func:`plot_reconstruction`: top and side views of the scored points, GT object boxes drawn.
* :func:`plot_sizes`: measured vs true object sizes (the paper's Table II as bars).
* :func:`plot_turbidity`: mean object-size error (and Chamfer) against NTU for several methods.
* :func:`write_report`: ``report.md`` + figures for one evaluation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from sonar_mast3r.eval.evaluate import EvalResult
from sonar_mast3r.eval.objects import SizeTable
from sonar_mast3r.io.atomic import atomic_open, staged_outputs, write_text
from sonar_mast3r.io.dataset import ObjectTruth


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)


def _box_corners_xy(o: ObjectTruth) -> np.ndarray:
    """Footprint (5, 2) of an oriented box projected on the floor (closed polygon)."""
    h = 0.5 * np.asarray(o.extents)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    c = o.center + (signs * h) @ np.asarray(o.rotation).T
    from scipy.spatial import ConvexHull

    xy = c[:, :2]
    hull = ConvexHull(xy)
    v = xy[hull.vertices]
    return np.vstack([v, v[:1]])


def _fmt(x: float | None, spec: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, spec)


def plot_reconstruction(
    points: np.ndarray | None,
    colors: np.ndarray | None,
    objects: Sequence[ObjectTruth],
    path: str | Path,
    title: str = "",
    max_points: int = 150_000,
    seed: int = 0,
) -> Path:
    """Top (x-y) and side (x-z) scatter views of ``points`` (N, 3) coloured by ``colors``."""
    plt = _plt()
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.2, 1]})
    pts = np.zeros((0, 3)) if points is None else np.asarray(points)
    if len(pts) > max_points:
        idx = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
        pts = pts[idx]
        colors = None if colors is None else np.asarray(colors)[idx]
    c = (np.asarray(colors, float) / 255.0) if colors is not None and len(pts) else None
    size = float(np.clip(3e4 / max(len(pts), 1), 0.3, 6.0))  # sparse clouds (grids) stay visible
    # A few stray points (a flying pixel metres away) must not shrink the map to a corner:
    # the views span the 0.1-99.9 % range of the points and the objects, 5 cm wider.
    lims = None
    if len(pts) >= 100:
        corners = np.concatenate([_box_corners_xy(o)[:, :2] for o in objects]) if objects else None
        lo, hi = np.quantile(pts, [0.001, 0.999], axis=0)
        if corners is not None:
            lo[:2], hi[:2] = np.minimum(lo[:2], corners.min(0)), np.maximum(hi[:2], corners.max(0))
        lims = (lo - 0.05, hi + 0.05)
    for ax, (a, b), name in zip(
        axes, [(0, 1), (0, 2)], ["top view (x-y)", "side view (x-z)"], strict=True
    ):
        if lims is not None:
            ax.set_xlim(lims[0][a], lims[1][a])
            ax.set_ylim(lims[0][b], lims[1][b])
            inside = (pts[:, [a, b]] >= lims[0][[a, b]]) & (pts[:, [a, b]] <= lims[1][[a, b]])
            n_out = int((~inside.all(1)).sum())
            if n_out:
                name = f"{name}, {n_out} points outside"
        if len(pts):
            order = np.argsort(pts[:, 3 - a - b]) if (a, b) == (0, 1) else np.argsort(-pts[:, 1])
            ax.scatter(
                pts[order, a],
                pts[order, b],
                s=size,
                c=c[order] if c is not None else pts[order, 2],
                cmap=None if c is not None else "viridis",
                linewidths=0,
                rasterized=True,
            )
        else:
            ax.text(
                0.5,
                0.5,
                "no reconstruction",
                ha="center",
                va="center",
                transform=ax.transAxes,
                fontsize=14,
                color="crimson",
            )
        if (a, b) == (0, 1):
            for o in objects:
                poly = _box_corners_xy(o)
                ax.plot(poly[:, 0], poly[:, 1], "-", color="orange", lw=0.9)
                ax.annotate(
                    o.name, o.center[:2], fontsize=7, color="darkorange", ha="center", va="center"
                )
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel(["y [m]", "z [m]"][b - 1])
        ax.set_title(name)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    _save(fig, path)
    return path


def plot_sizes(table: SizeTable, path: str | Path, title: str = "") -> Path:
    """Grouped bars: true vs measured size per object, % error written above each pair."""
    plt = _plt()
    path = Path(path)
    rows = table.rows
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(rows) + 2), 4))
    truth = [r.truth for r in rows]
    meas = [r.measured if r.measured is not None else 0.0 for r in rows]
    ax.bar(x - 0.2, truth, 0.4, label="ground truth", color="#9aa7b1")
    ax.bar(x + 0.2, meas, 0.4, label="measured", color="#2a7ab9")
    for i, r in enumerate(rows):
        label = "ND" if r.rel_error is None else f"{100 * r.rel_error:+.1f}%"
        ax.text(i, max(truth[i], meas[i]) + 0.01, label, ha="center", fontsize=8)
    ax.set_xticks(x, [r.name for r in rows], rotation=30, ha="right")
    ax.set_ylabel("size [m]")
    sub = (
        f"mean |error| {_fmt(100 * table.mean_abs_rel_error, '.1f')}%, "
        f"scale bias {_fmt(100 * table.scale_bias, '+.1f')}%"
    )
    ax.set_title(f"{title}\n{sub}" if title else sub)
    ax.set_ylim(0, 1.3 * max([*truth, *meas, 1e-3]))
    ax.legend(loc="upper left", fontsize=8, ncols=2)
    ax.grid(axis="y", alpha=0.3)
    _save(fig, path)
    return path


def plot_turbidity(
    series: dict[str, list[tuple[float, float | None, float | None]]],
    path: str | Path,
    title: str = "Object-size error and Chamfer distance against turbidity",
    bands: dict[str, list[tuple[float, tuple | None, tuple | None]]] | None = None,
) -> Path:
    """Two panels against NTU: mean |size error| [%] and Chamfer-L1 [mm], one line per method.

    ``series[method]`` holds ``(ntu, mean_size_error_pct or None, chamfer_m or None)``;
    None (no reconstruction) is drawn as a cross on the x axis. ``bands[method]``, when
    given, holds ``(ntu, (lo, hi) size error or None, (lo, hi) chamfer_m or None)``, drawn
    as a shaded range around the line (e.g. the spread over simulator seeds).
    """
    plt = _plt()
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for method, pts in series.items():
        pts = sorted(pts)
        ntu = np.array([p[0] for p in pts])
        for ax, k, scale in ((axes[0], 1, 1.0), (axes[1], 2, 1000.0)):
            v = np.array([np.nan if p[k] is None else p[k] * scale for p in pts], float)
            (line,) = ax.plot(ntu, v, "o-", label=method)
            if bands and method in bands:
                b = sorted(bands[method], key=lambda q: q[0])
                lo = np.array([np.nan if q[k] is None else q[k][0] * scale for q in b], float)
                hi = np.array([np.nan if q[k] is None else q[k][1] * scale for q in b], float)
                x = np.array([q[0] for q in b])
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            miss = ~np.isfinite(v)
            if miss.any():
                ax.plot(
                    ntu[miss],
                    np.zeros(miss.sum()),
                    "x",
                    color=line.get_color(),
                    ms=9,
                    clip_on=False,
                )
    axes[0].set_ylabel("mean |object-size error| [%]")
    axes[1].set_ylabel("Chamfer-L1 [mm]")
    for ax in axes:
        ax.set_xlabel("turbidity [NTU]")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.suptitle(title + "  (x on the axis: no value: no reconstruction or no object found)")
    _save(fig, path)
    return path


def size_table_markdown(table: SizeTable) -> str:
    """The object table (object, measured, truth, error, % error) with its summary lines."""
    lines = [
        "| object | definition | measured [m] | truth [m] | error [m] | error [%] | points |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in table.rows:
        pct = None if r.rel_error is None else 100 * r.rel_error
        lines.append(
            f"| {r.name} | {r.size_definition} | {_fmt(r.measured) if r.detected else 'ND'} | "
            f"{r.truth:.3f} | {_fmt(r.abs_error, '+.3f')} | {_fmt(pct, '+.1f')} | {r.n_points} |"
        )
    lines.append("")
    lines.append(
        f"Mean |error|: **{_fmt(100 * table.mean_abs_rel_error, '.1f')}%** over "
        f"{len(table.detected)}/{len(table.rows)} detected objects; scale bias (mean signed "
        f"error): **{_fmt(100 * table.scale_bias, '+.1f')}%**."
    )
    return "\n".join(lines)


def summary_markdown(res: EvalResult) -> str:
    """Surface / occupancy / trajectory summary tables of one evaluation."""
    out = []
    if not res.produced and res.occupancy_surface is not None:
        out.append("**No point reconstruction** (an occupancy grid only: see its IoU below).\n")
    elif not res.produced:
        out.append("**No reconstruction was produced.**\n")
    if res.alignment.get("kind") == "sim3":
        how = {
            "symmetric": "ICP on the trimmed Chamfer distance",
            "one-sided": "ICP of the points to the ground truth",
            "rigid": "the keyframe trajectory's scale, rigid ICP",
        }.get(res.alignment.get("icp", ""), "")
        out.append(
            f"Scored after a similarity alignment to the ground truth (scale "
            f"{res.alignment['scale']:.4f}{'; ' + how if how else ''}): the method has no "
            "metric scale of its own.\n"
        )
    if res.scene is not None:
        out.append(
            "| region | accuracy mean [mm] | completeness mean [mm] | Chamfer-L1 [mm] | "
            + " | ".join(f"F@{k}" for k in res.scene.fscore)
            + " | points |"
        )
        out.append("|---|---:|---:|---:|" + "---:|" * len(res.scene.fscore) + "---:|")
        for name, m in (("scene ROI", res.scene), ("objects", res.objects_surface)):
            if m is None:
                continue
            out.append(
                f"| {name} | {_fmt(1000 * m.accuracy.mean, '.1f')} | "
                f"{_fmt(1000 * m.completeness.mean, '.1f')} | {_fmt(1000 * m.chamfer_l1, '.1f')} | "
                + " | ".join(f"{v:.3f}" for v in m.fscore.values())
                + f" | {m.n_points} |"
            )
        out.append("")
        m = res.scene
        if m.n_gt_whole and m.n_gt_samples < m.n_gt_whole:
            whole = m.completeness_whole.mean if m.completeness_whole else float("nan")
            out.append(
                f"Completeness is over the ground-truth surface the camera or the sonar saw "
                f"({m.n_gt_samples} of {m.n_gt_whole} samples); over the whole surface in the "
                f"ROI it is {_fmt(1000 * whole, '.1f')} mm."
            )
        if res.points_outside_roi:
            out.append(
                f"{res.points_outside_roi} points lie outside the ROI, where there is no "
                "ground truth, and are not scored."
            )
        out.append("")
    occ = [
        (n, m)
        for n, m in (
            ("GT occupancy", res.occupancy_gt),
            ("GT surface voxels", res.occupancy_surface),
        )
        if m is not None
    ]
    if occ:
        out.append("| voxel grid vs | voxel [m] | IoU | precision | recall |")
        out.append("|---|---:|---:|---:|---:|")
        for n, m in occ:
            out.append(
                f"| {n} | {m.voxel_size:.3f} | {_fmt(m.iou)} | {_fmt(m.precision)} | "
                f"{_fmt(m.recall)} |"
            )
        out.append("")
    t = res.trajectory
    if t is not None:
        out.append(
            "| keyframes | alignment | scale | ATE RMSE [mm] | rotation RMSE [deg] | "
            "RPE trans [mm] | RPE rot [deg] |"
        )
        out.append("|---:|---|---:|---:|---:|---:|---:|")
        out.append(
            f"| {t.n_poses} | {t.alignment} | {t.scale:.4f} | {1000 * t.ate_rmse:.1f} | "
            f"{t.rot_rmse_deg:.2f} | {_fmt(1000 * t.rpe_trans_rmse, '.1f')} | "
            f"{_fmt(t.rpe_rot_rmse_deg, '.2f')} |"
        )
        out.append("")
    return "\n".join(out)


def write_report(
    res: EvalResult,
    objects: Sequence[ObjectTruth],
    out_dir: str | Path,
    title: str | None = None,
    *,
    stage: Callable[[str], Path] | None = None,
) -> Path:
    """Write ``report.md``, ``recon_views.png`` and ``object_sizes.png`` into ``out_dir``, as
    one set (:func:`~sonar_mast3r.io.atomic.staged_outputs`; ``stage``: the caller's set, to
    which ``metrics.json`` may belong too)."""
    out_dir = Path(out_dir)
    if stage is None:
        with staged_outputs(out_dir) as own:
            return write_report(res, objects, out_dir, title, stage=own)
    name = res.dataset.get("name", "dataset")
    title = title or f"Evaluation of {res.method} on {name}"
    ntu = res.dataset.get("ntu")
    sub = f" ({ntu} NTU)" if ntu is not None else ""
    plot_reconstruction(
        res.points_eval,
        res.colors_eval,
        objects,
        stage("recon_views.png"),
        f"{res.method} on {name}{sub}",
    )
    parts = [f"# {title}\n", f"Dataset: `{name}`{sub}. Run: `{res.run.get('dir', '')}`.\n"]
    modes = res.run.get("frame_modes")
    if modes:
        parts.append("Frames per mode: " + ", ".join(f"{k} {v}" for k, v in modes.items()) + ".\n")
    fb = res.run.get("fallback")
    if fb and fb.get("mode") == "fill":
        parts.append(
            f"Where the camera saw nothing the {fb['source']} model fills in ({fb['reason']}).\n"
        )
    elif fb:
        parts.append(f"The optics failed: the map is the {fb['source']} model ({fb['reason']}).\n")
    parts.append("## Reconstruction\n")
    parts.append("![reconstruction views](recon_views.png)\n")
    parts.append(summary_markdown(res))
    if res.sizes is not None and res.sizes.rows:
        plot_sizes(res.sizes, stage("object_sizes.png"), f"{res.method} on {name}{sub}")
        parts.append("## Object sizes (as the paper's Table II)\n")
        parts.append(size_table_markdown(res.sizes) + "\n")
        parts.append("![object sizes](object_sizes.png)\n")
    parts.append("Metric definitions and the `metrics.json` schema: `docs/evaluation.md`.\n")
    write_text(stage("report.md"), "\n".join(parts))
    return out_dir / "report.md"
