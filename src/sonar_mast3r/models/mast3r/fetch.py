"""Download of the official MASt3R weights (non-commercial licence; never shipped with us)."""

from __future__ import annotations

import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

from sonar_mast3r.errors import CheckpointError

CHECKPOINT_NAME = "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"
OFFICIAL_URL = f"https://download.europe.naverlabs.com/ComputerVision/MASt3R/{CHECKPOINT_NAME}"
LICENCE_URL = "https://github.com/naver/mast3r/blob/main/LICENSE"
LICENCE_TEXT = f"""\
The MASt3R weights (c) NAVER Corp. / NAVER LABS Europe are distributed under the
Creative Commons Attribution-NonCommercial-ShareAlike 4.0 licence (CC BY-NC-SA 4.0):
non-commercial use only, attribution required, derivatives under the same licence. The
datasets the model was trained on carry licences of their own. Full terms: {LICENCE_URL}
sonar-mast3r itself (MIT licence) contains no MASt3R code or weights; by downloading you
accept the licence of the weights for your use."""

_CHUNK = 1 << 20


def download_checkpoint(
    dest: str | Path,
    url: str = OFFICIAL_URL,
    timeout: float = 30.0,
    progress: Callable[[int, int | None], None] | None = None,
    verify: Callable[[Path], None] | None = None,
) -> Path:
    """Stream ``url`` to ``dest`` atomically (a partial download never appears at ``dest``).

    Args:
        dest: target file.
        url: source (the official NAVER LABS address by default).
        timeout: seconds to wait for the connection and for each read.
        progress: called as ``progress(bytes_done, total_or_None)`` after every chunk.
        verify: called with the complete temporary file before it is renamed to ``dest``;
            an exception it raises leaves nothing at ``dest``.

    Raises:
        CheckpointError: the server cannot be reached (offline machine), answers with an
            error, or the transfer breaks off.
    """
    from sonar_mast3r.models.mast3r.checkpoint import _atomic_target

    dest = Path(dest)
    if dest.is_dir():  # os.replace onto it would fail only after the whole download
        raise CheckpointError(
            f"{dest} is a folder; give the file to write, e.g. {dest / CHECKPOINT_NAME}"
        )
    try:  # a destination that cannot be written is no network problem: say so first
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CheckpointError(f"cannot write {dest}: {exc}") from None
    try:
        request = urllib.request.Request(url)
    except ValueError as exc:  # "unknown url type": no scheme, a typo
        raise CheckpointError(f"{url!r} is not a download address ({exc})") from None
    try:
        with urllib.request.urlopen(request, timeout=timeout) as resp, _atomic_target(dest) as tmp:
            total = resp.headers.get("Content-Length")
            total_n = int(total) if total and total.isdigit() else None
            done = 0
            with tmp.open("wb") as fh:
                while chunk := resp.read(_CHUNK):
                    try:
                        fh.write(chunk)
                    except OSError as exc:  # disk full etc.: not a network problem
                        raise CheckpointError(f"cannot write {dest}: {exc}") from exc
                    done += len(chunk)
                    if progress is not None:
                        progress(done, total_n)
            if total_n is not None and done != total_n:
                raise CheckpointError(
                    f"download of {url} stopped after {done} of {total_n} bytes; run fetch again"
                )
            if verify is not None:
                verify(tmp)
    except urllib.error.HTTPError as exc:
        raise CheckpointError(
            f"could not download {url}: the server answered HTTP {exc.code} {exc.reason}"
        ) from exc
    except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise CheckpointError(
            f"could not download {url} ({reason}). This machine looks offline or cannot reach "
            "the server. Download the file on a machine with internet access, e.g. "
            f"`curl -L -o {CHECKPOINT_NAME} {url}`, copy it here and pass its path to the "
            "commands that need it (or convert it with `sonar-mast3r checkpoint convert`)."
        ) from exc
    return dest
