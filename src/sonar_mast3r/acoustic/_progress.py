"""Batched iteration with an optional rich progress bar (shared by the carving modes)."""

from __future__ import annotations

from collections.abc import Iterator


def batches(n: int, size: int, progress: bool, description: str) -> Iterator[slice]:
    """Yield slices ``[k, k + size)`` covering ``range(n)``; show a progress bar if asked."""
    starts = range(0, n, size)
    if not progress:
        for k in starts:
            yield slice(k, min(k + size, n))
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        transient=False,
    ) as bar:
        task = bar.add_task(description, total=n)
        for k in starts:
            sl = slice(k, min(k + size, n))
            yield sl
            bar.update(task, advance=sl.stop - sl.start)
