"""Loading pickles that must hold only plain data (lists, tuples and numbers).

Plain :func:`pickle.load` executes whatever callable a file names (``os.system``, ...), so
a dataset pickle from the internet must never go through it. :func:`load_plain_pickle` has
three independent guards:

1. Every opcode is checked against an allow-list before anything is built: only opcodes
   that make lists, tuples, ints, floats, bools and ``None`` (plus framing and memo
   bookkeeping) pass. Opcodes that look up globals, call objects or build dicts, strings,
   sets or bytes are refused.
2. The unpickler's :meth:`PlainUnpickler.find_class` refuses every global lookup and
   :meth:`PlainUnpickler.persistent_load` every persistent id, so no callable can ever be
   reached even if guard 1 were bypassed.
3. The loaded object is walked and must consist only of the allowed types.

Any violation raises :class:`~sonar_mast3r.errors.UnsafePickleError` naming the file.
"""

from __future__ import annotations

import io
import pickle
import pickletools
from pathlib import Path
from typing import Any, NoReturn

from sonar_mast3r.errors import DatasetError, UnsafePickleError

#: Opcodes that can only produce lists, tuples, numbers, bools and None.
_ALLOWED_OPCODES = frozenset(
    {
        # framing / protocol / end
        "PROTO", "FRAME", "STOP",
        # stack and memo bookkeeping
        "MARK", "POP", "POP_MARK", "DUP",
        "PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE", "GET", "BINGET", "LONG_BINGET",
        # numbers, bools, None
        "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4",
        "FLOAT", "BINFLOAT", "NONE", "NEWTRUE", "NEWFALSE",
        # lists and tuples
        "EMPTY_LIST", "APPEND", "APPENDS", "LIST",
        "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3",
    }
)  # fmt: skip

_PLAIN_TYPES = (int, float, bool, type(None))

#: Largest pickle we agree to parse (plain pose lists are kilobytes to a few megabytes).
MAX_PICKLE_BYTES = 256 * 1024 * 1024


class PlainUnpickler(pickle.Unpickler):
    """An unpickler that refuses every global/class lookup and every persistent id."""

    def __init__(self, file: Any, source: str | Path = "<pickle>") -> None:
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> NoReturn:
        raise UnsafePickleError(
            self._source,
            f"pickle refers to {module}.{name}; only plain lists, tuples and numbers are "
            "accepted (the file may be malicious; it was not executed)",
        )

    def persistent_load(self, pid: Any) -> NoReturn:
        raise UnsafePickleError(self._source, "pickle uses persistent ids; refused")


def loads_plain_pickle(data: bytes, source: str | Path = "<bytes>") -> Any:
    """Unpickle ``data`` that may hold only nested lists/tuples of int/float/bool/None.

    Raises :class:`UnsafePickleError` for anything else (nothing is executed) and
    :class:`DatasetError` for a truncated or corrupt pickle.
    """
    _check_opcodes(data, source)
    try:
        obj = PlainUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # truncated stream, bad opcode arguments, recursion
        raise DatasetError(source, f"cannot read pickle: {type(exc).__name__}: {exc}") from None
    _check_plain(obj, source)
    return obj


def load_plain_pickle(path: str | Path) -> Any:
    """Load a pickle file that may hold only nested lists/tuples of numbers (and None/bools).

    Used for the OASIS ``son_poses.pkl`` / ``cam_poses.pkl`` files. Raises
    :class:`UnsafePickleError` if the file would build or call anything else (it is never
    executed), :class:`DatasetError` if it is missing, too large, truncated or corrupt.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "pickle file not found")
    size = path.stat().st_size
    if size > MAX_PICKLE_BYTES:
        raise DatasetError(path, f"pickle is {size} bytes, larger than {MAX_PICKLE_BYTES}")
    return loads_plain_pickle(path.read_bytes(), path)


def _check_opcodes(data: bytes, source: str | Path) -> None:
    try:
        for opcode, _arg, pos in pickletools.genops(data):
            if opcode.name not in _ALLOWED_OPCODES:
                raise UnsafePickleError(
                    source,
                    f"pickle opcode {opcode.name} at byte {pos} is not allowed; only plain "
                    "lists, tuples and numbers are accepted (nothing was executed)",
                )
    except UnsafePickleError:
        raise
    except Exception as exc:  # truncated / garbage stream
        raise DatasetError(source, f"cannot read pickle: {exc}") from None


def _check_plain(obj: Any, source: str | Path) -> None:
    stack, seen = [obj], set()
    while stack:
        item = stack.pop()
        if isinstance(item, list | tuple):
            if id(item) not in seen:  # memo references can make a list contain itself
                seen.add(id(item))
                stack.extend(item)
        elif not isinstance(item, _PLAIN_TYPES):
            raise UnsafePickleError(
                source, f"pickle holds a {type(item).__name__}; only lists, tuples and numbers"
            )
