"""Safe checkpoint reading, strict key/shape checking and .pth -> .safetensors conversion.

The official ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth`` is a torch zip pickle
``{"model": state_dict, "args": argparse.Namespace(...)}``; the namespace holds the training
arguments (plain strings and numbers), among them ``model``, the constructor call
(spec-mast3r-model.md §1). It is unpickled with ``torch.load(weights_only=True)`` and an
explicit allow-list of exactly that one extra global. Before unpickling, the pickle's global
references are listed without executing anything and every global outside torch's tensor
rebuilders and our allow-list is refused with :class:`~sonar_mast3r.errors.CheckpointError`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pickle
import re
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sonar_mast3r.errors import CheckpointError

#: Extra globals the official checkpoint's pickle needs beyond torch's tensor rebuilders.
ALLOWED_GLOBALS: tuple[Any, ...] = (argparse.Namespace,)
_ALLOWED_NAMES = frozenset(f"{g.__module__}.{g.__qualname__}" for g in ALLOWED_GLOBALS)
#: safetensors metadata key under which :func:`convert_checkpoint` keeps the constructor string.
META_CONSTRUCTOR = "mast3r_constructor"


@dataclass
class Checkpoint:
    """A checkpoint read from disk: tensors plus what the file says about itself."""

    path: Path
    format: str
    """``"pth"`` or ``"safetensors"``."""
    state_dict: dict[str, torch.Tensor]
    constructor: str | None = None
    """Stored constructor call (``ckpt["args"].model``), if any."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Other top-level entries (e.g. ``epoch``) and safetensors metadata, as plain values."""

    def info(self) -> dict[str, Any]:
        """Small JSON-able summary for run metadata."""
        return {
            "path": str(self.path),
            "format": self.format,
            "entries": len(self.state_dict),
            "constructor": self.constructor,
        }


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Read a ``.pth`` (torch pickle, safely) or ``.safetensors`` file, sniffed by content."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    with path.open("rb") as fh:
        head = fh.read(16)
    if len(head) < 8:
        raise CheckpointError(f"{path}: file is too small to be a checkpoint")
    if _looks_like_safetensors(head):
        return _read_safetensors(path)
    return _read_pth(path)


def _looks_like_safetensors(head: bytes) -> bool:
    n = int.from_bytes(head[:8], "little")
    return 0 < n < 1 << 30 and head[8:9] == b"{"


def _read_safetensors(path: Path) -> Checkpoint:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = dict(f.metadata() or {})
            sd = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iter)
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc
    return Checkpoint(path, "safetensors", sd, meta.get(META_CONSTRUCTOR), {"metadata": meta})


def _read_pth(path: Path) -> Checkpoint:
    is_zip = zipfile.is_zipfile(path)
    if is_zip:
        try:
            found = torch.serialization.get_unsafe_globals_in_checkpoint(str(path))
        except Exception as exc:
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({exc})") from exc
        refused = sorted(set(found) - _ALLOWED_NAMES)
        if refused:
            raise CheckpointError(_refusal(path, refused))
    try:
        with torch.serialization.safe_globals(list(ALLOWED_GLOBALS)):
            obj = torch.load(str(path), map_location="cpu", weights_only=True, mmap=is_zip)
    except pickle.UnpicklingError as exc:
        msg = str(exc)
        names = sorted(set(re.findall(r"GLOBAL ([\w.]+)", msg)))
        if not names:
            m = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\n|$)", msg, re.S)
            names = [f"unsupported pickle content ({m.group(1).strip() if m else 'unknown'})"]
        raise CheckpointError(_refusal(path, names)) from exc
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    return _from_object(path, obj)


def _refusal(path: Path, names: list[str]) -> str:
    return (
        f"{path}: refusing to unpickle: the file references {', '.join(names)}, which is not "
        "on the allow-list (tensors and argparse.Namespace only). Nothing in it was executed. "
        "A genuine MASt3R checkpoint needs nothing else: the file is damaged, not a MASt3R "
        "checkpoint, or crafted to run code."
    )


def _from_object(path: Path, obj: Any) -> Checkpoint:
    """Pick the state dict and constructor string out of an unpickled checkpoint."""
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(obj).__name__}")
    constructor = None
    extra: dict[str, Any] = {}
    if "model" in obj and isinstance(obj["model"], Mapping):
        sd = obj["model"]
        args = obj.get("args")
        if isinstance(args, argparse.Namespace):
            constructor = getattr(args, "model", None)
        elif isinstance(args, Mapping):
            constructor = args.get("model")
        extra = {k: v for k, v in obj.items() if k not in ("model", "args", "optimizer")}
    else:
        sd = obj
    bad = [k for k, v in sd.items() if not (isinstance(k, str) and isinstance(v, torch.Tensor))]
    if bad:
        raise CheckpointError(f"{path}: state dict has non-tensor entries: {bad[:5]}")
    if constructor is not None and not isinstance(constructor, str):
        constructor = None
    return Checkpoint(path, "pth", dict(sd), constructor, extra)


# ---------------------------------------------------------------------------- key checking
def expected_layout(net: nn.Module) -> dict[str, tuple[int, ...]]:
    """Every state-dict entry of ``net`` with its shape (works on the meta device)."""
    return {k: tuple(v.shape) for k, v in net.state_dict().items()}


def alias_groups(net: nn.Module) -> list[list[str]]:
    """Names that refer to one parameter (e.g. ``scratch.layer_rn.0`` / ``scratch.layer1_rn``)."""
    groups: dict[int, list[str]] = {}
    for name, p in net.named_parameters(remove_duplicate=False):
        groups.setdefault(id(p), []).append(name)
    return [g for g in groups.values() if len(g) > 1]


def check_state_dict(
    net: nn.Module, sd: Mapping[str, torch.Tensor], source: str = "checkpoint"
) -> dict[str, torch.Tensor]:
    """Strictly match ``sd`` against ``net``; returns it with aliases filled in.

    An alias may appear under either name or both (then both must be equal). Raises
    :class:`CheckpointError` naming missing keys, unexpected keys and shape mismatches.
    """
    expected = expected_layout(net)
    out = dict(sd)
    for group in alias_groups(net):
        present = [n for n in group if n in out]
        if not present:
            continue
        ref = out[present[0]]
        for n in present[1:]:
            if out[n].shape != ref.shape or not torch.equal(out[n], ref):
                raise CheckpointError(
                    f"{source}: aliased entries {present[0]} and {n} should be the same tensor "
                    "but differ"
                )
        for n in group:
            out.setdefault(n, ref)
    missing = sorted(set(expected) - set(out))
    unexpected = sorted(set(out) - set(expected))
    shapes = [
        f"{k}: file {tuple(out[k].shape)} vs model {expected[k]}"
        for k in expected
        if k in out and tuple(out[k].shape) != expected[k]
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys: {_abbrev(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys: {_abbrev(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches: {_abbrev(shapes)}")
        raise CheckpointError(
            f"{source} does not match the MASt3R architecture ({'; '.join(parts)}). Is it the "
            "right checkpoint, and does the config describe it?"
        )
    nonfloat = [k for k, v in out.items() if v.dtype not in _WEIGHT_DTYPES]
    if nonfloat:
        raise CheckpointError(
            f"{source}: weights of another dtype than float16/bfloat16/float32/float64: "
            f"{_abbrev(nonfloat)}"
        )
    odd = [k for k, v in out.items() if v.layout != torch.strided or v.is_meta]
    if odd:  # sparse or meta tensors would fail later, untyped
        raise CheckpointError(f"{source}: sparse or meta (data-less) tensors: {_abbrev(odd)}")
    bad = [k for k, v in out.items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{source}: NaN or infinite weights in {_abbrev(bad)}")
    return out


_WEIGHT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _abbrev(items: list[str], n: int = 12) -> str:
    shown = ", ".join(items[:n])
    return shown + (f", ... (+{len(items) - n} more)" if len(items) > n else "")


def load_into(net: nn.Module, sd: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Check ``sd`` strictly and load it into ``net`` (also a meta-device net: tensors are
    assigned, cast to float32, without an extra copy when they already are)."""
    full = check_state_dict(net, sd, source)
    full = {k: v.to(torch.float32) for k, v in full.items()}
    on_meta = any(p.is_meta for p in net.parameters())
    net.load_state_dict(full, strict=True, assign=on_meta)


# ---------------------------------------------------------------------------- conversion
@contextlib.contextmanager
def _atomic_target(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` that is renamed onto it when the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def convert_checkpoint(
    src: str | Path, dst: str | Path, config: Mapping[str, Any] | None = None
) -> Checkpoint:
    """Convert a checkpoint to ``.safetensors`` after checking it against the architecture.

    All state-dict names are kept (aliases stored as separate copies, as in the reference's
    own state dict), and the stored constructor string goes into the file's metadata.
    The output is written atomically. Returns the checkpoint that was read.
    """
    from safetensors.torch import save_file

    from sonar_mast3r.models.mast3r.model import Mast3rNet, resolve_config

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise CheckpointError(f"{dst}: output would overwrite the input")
    if dst.is_dir():  # found before the (long) read and check, not at the final rename
        raise CheckpointError(f"{dst} is a folder; give the .safetensors file to write")
    ckpt = read_checkpoint(src)
    cfg = resolve_config(config, ckpt.constructor)
    with torch.device("meta"):
        net = Mast3rNet(cfg)
    full = check_state_dict(net, ckpt.state_dict, str(src))
    order = list(expected_layout(net))
    seen: set[int] = set()
    tensors: dict[str, torch.Tensor] = {}
    for k in order:
        t = full[k].to(torch.float32).contiguous()
        key = t.untyped_storage().data_ptr()
        tensors[k] = t.clone() if key in seen else t
        seen.add(key)
    meta = {"format": "pt", "source": src.name}
    if ckpt.constructor:
        meta[META_CONSTRUCTOR] = ckpt.constructor
    with _atomic_target(dst) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
    return ckpt
