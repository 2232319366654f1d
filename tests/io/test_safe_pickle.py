"""The restricted unpickler: plain lists/tuples/numbers load, anything else is refused unrun."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sonar_mast3r.errors import DatasetError, UnsafePickleError
from sonar_mast3r.io.safe_pickle import PlainUnpickler, load_plain_pickle, loads_plain_pickle


class _Exploit:
    """Unpickling this with plain pickle would run ``os.system``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_plain_data_loads(tmp_path, protocol):
    data = [[[1.0, -2.5, 3, None], (True, False, 10**30)], []]
    f = tmp_path / "poses.pkl"
    f.write_bytes(pickle.dumps(data, protocol=protocol))
    out = load_plain_pickle(f)
    assert out == data


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_code_executing_pickle_is_refused_and_not_run(tmp_path, protocol):
    marker = tmp_path / "pwned"
    payload = pickle.dumps([[1.0], _Exploit(marker)], protocol=protocol)
    # Sanity: the payload really is dangerous with plain pickle (run on a copy of the marker).
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(_Exploit(probe), protocol=protocol))
    assert probe.exists()

    f = tmp_path / "evil.pkl"
    f.write_bytes(payload)
    with pytest.raises(UnsafePickleError) as err:
        load_plain_pickle(f)
    assert "evil.pkl" in str(err.value)
    assert not marker.exists()


def test_unpickler_find_class_refuses_even_without_opcode_scan(tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Exploit(marker), protocol=4)
    with pytest.raises(UnsafePickleError, match=r"posix\.system|os\.system|nt\.system"):
        PlainUnpickler(io.BytesIO(payload), "x.pkl").load()
    assert not marker.exists()


@pytest.mark.parametrize("obj", [{"a": 1}, "text", b"bytes", {1, 2}, [1.0, "x"], 1j])
def test_non_numeric_containers_are_refused(obj):
    with pytest.raises(UnsafePickleError):
        loads_plain_pickle(pickle.dumps(obj, protocol=4))


def test_self_referencing_list_terminates():
    a: list = [1.0]
    a.append(a)
    out = loads_plain_pickle(pickle.dumps(a, protocol=4))
    assert out[0] == 1.0 and out[1] is out


def test_truncated_and_missing_files(tmp_path):
    f = tmp_path / "cut.pkl"
    f.write_bytes(pickle.dumps([[1.0, 2.0]] * 10, protocol=4)[:-7])
    with pytest.raises(DatasetError, match=r"cut\.pkl"):
        load_plain_pickle(f)
    with pytest.raises(DatasetError, match="not found"):
        load_plain_pickle(tmp_path / "missing.pkl")
    g = tmp_path / "garbage.pkl"
    g.write_bytes(b"\x00\x01garbage")
    with pytest.raises(DatasetError):
        load_plain_pickle(g)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 60))
def test_arbitrary_bytes_only_raise_typed_errors(noise, cut):
    # Random bytes and corrupted valid pickles either load as plain data or raise DatasetError.
    base = pickle.dumps([[0.5, 1, None], (2.0,)], protocol=4)
    for data in (noise, base[:cut] + noise, base[: len(base) - cut]):
        try:
            out = loads_plain_pickle(data)
        except DatasetError:
            continue
        assert isinstance(out, list | tuple | int | float | bool | type(None))
