"""Atomic output: write to a temporary file beside the target, then rename over it.

A crash or a full disk never leaves a half-written output behind, and an existing file is
only replaced once its successor is complete. :func:`staged_outputs` does the same for the
several files of one command: none replaces its predecessor until all are written.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from sonar_mast3r.errors import ConfigError


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open ``path`` for writing through a temporary file that is renamed into place on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600; give the output the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str) -> None:
    """Write a text file atomically (UTF-8)."""
    with atomic_open(path, "w") as fh:
        fh.write(text)


def write_json(path: str | Path, obj: Any, indent: int = 2) -> None:
    """Write JSON atomically; numpy scalars and arrays are converted to plain Python."""
    write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def write_npz(path: str | Path, compress: bool = True, **arrays: np.ndarray) -> None:
    """Write an ``.npz`` archive atomically."""
    with atomic_open(path, "wb") as fh:
        (np.savez_compressed if compress else np.savez)(fh, **arrays)


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write bytes atomically."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


@contextlib.contextmanager
def staged_outputs(folder: str | Path) -> Iterator[Callable[[str], Path]]:
    """Write several files into ``folder`` as one set.

    Yields ``stage(name) -> Path``: a hidden path in ``folder`` to write ``name`` to (with the
    ``write_*`` functions or any writer). When the block ends without an error, every staged
    file is renamed onto its name, in the order staged, so a command's last file (its
    ``run.json``, say) lands last. On an error the staged files are removed and the folder's
    previous outputs are left as they were: a failed re-run never mixes new files with old.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex[:12]
    staged: dict[str, Path] = {}

    def stage(name: str) -> Path:
        if Path(name).name != name:
            raise ValueError(f"staged output {name!r} must be a plain file name")
        p = Path(name)  # the suffix stays last: writers that choose a format by it still can
        staged[name] = folder / f".{p.stem}.staged-{token}{p.suffix}"
        return staged[name]

    try:
        yield stage
        for name, tmp in staged.items():
            if not tmp.exists():
                raise FileNotFoundError(f"staged output {name!r} was never written")
        for name, tmp in staged.items():
            os.replace(tmp, folder / name)
    finally:
        for tmp in staged.values():
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def check_output_dir(path: str | Path) -> Path:
    """``path`` if outputs can go into it (a folder, or nothing yet), else a ConfigError.

    Commands call it before their work, so that an ``--out`` naming a file, or a place that
    cannot be written (no permission, read-only file system), fails at once, not after it.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"--out {p}: exists and is not a folder (give a folder for the outputs)")
    check_writable(p, "--out")
    return p


def check_writable(path: str | Path, what: str = "--out", *, beside: bool = False) -> None:
    """Raise :class:`ConfigError` unless files can be created inside the folder ``path``
    (``beside``: next to ``path``, where a temporary copy of it is built).

    Probes that folder when it exists, else its nearest existing ancestor (the folders that
    would be created below it) with a temporary file that is removed at once; nothing else
    is created.
    """
    p = Path(path)
    probe = p.absolute().parent if beside else p.absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{what} {p}: {probe} is not a folder, so this cannot be created")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:
        raise ConfigError(
            f"{what} {p}: cannot write in {probe} ({exc.strerror or exc}); choose another place"
        ) from None
