"""Image file reading and writing shared by the dataset readers (Pillow; threaded batches)."""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

import numpy as np

from sonar_mast3r.errors import DatasetError

T = TypeVar("T")
R = TypeVar("R")


def read_gray(path: str | Path) -> np.ndarray:
    """Read an image as uint8 gray (H, W); colour files go through Pillow's ``convert("L")``
    (ITU-R 601-2 luma), exactly what the OASIS reference loader does."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            if im.mode != "L":
                im = im.convert("L")
            return np.asarray(im, dtype=np.uint8).copy()
    except FileNotFoundError:
        raise DatasetError(path, "image file not found") from None
    except Exception as exc:  # truncated or not an image
        raise DatasetError(path, f"cannot read image: {exc}") from None


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image as uint8 RGB (H, W, 3) (gray or RGBA files are converted)."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            if im.mode != "RGB":
                im = im.convert("RGB")
            return np.asarray(im, dtype=np.uint8).copy()
    except FileNotFoundError:
        raise DatasetError(path, "image file not found") from None
    except Exception as exc:
        raise DatasetError(path, f"cannot read image: {exc}") from None


def encode_image(image: np.ndarray, fmt: str = "png", quality: int = 95) -> bytes:
    """Encode a uint8 (H, W) or (H, W, 3) image as PNG (lossless) or JPEG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(image))
    if fmt == "png":
        im.save(buf, format="PNG", compress_level=1)
    elif fmt in ("jpg", "jpeg"):
        im.save(buf, format="JPEG", quality=quality)
    else:
        raise ValueError(f"unknown image format {fmt!r} (png or jpg)")
    return buf.getvalue()


def parallel_map(
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    progress: bool = False,
    description: str = "loading",
    workers: int | None = None,
) -> list[R]:
    """``[fn(x) for x in items]`` on a thread pool (image decoding releases the GIL), in order,
    with an optional rich progress bar. The first exception is re-raised."""
    if workers is None:
        workers = min(8, (os.cpu_count() or 1) + 1)
    if not items:
        return []
    if not progress:
        if workers <= 1 or len(items) < 4:
            return [fn(x) for x in items]
        with ThreadPoolExecutor(workers) as ex:
            return list(ex.map(fn, items))

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    out: list[R] = []
    with (
        Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
        ) as bar,
        ThreadPoolExecutor(max(1, workers)) as ex,
    ):
        task = bar.add_task(description, total=len(items))
        for result in ex.map(fn, items):
            out.append(result)
            bar.advance(task)
    return out
