"""Oculus ping structs and .oculus logs: exact round trips, bad input, fuzzing, corpus replay."""

from __future__ import annotations

import contextlib
import math
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io import oculus as oc

CORPUS = Path(__file__).parent / "corpus"


def _ping(version=2, dtype=np.uint8, gains=False, n_r=12, n_b=8, seed=0, pid=0):
    rng = np.random.default_rng(seed)
    hi = {np.uint8: 256, np.uint16: 65536, np.uint32: 2**31}[dtype]
    img = rng.integers(0, hi, (n_r, n_b)).astype(dtype)
    bearings = np.linspace(-65.0, 65.0, n_b)
    g = rng.uniform(0.5, 4.0, n_r).astype(np.float32) if gains else None
    msg = oc.encode_ping(img, bearings, 0.01, version=version, gains=g, ping_id=pid)
    return msg, img, bearings, g


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32])
@pytest.mark.parametrize("gains", [False, True])
def test_ping_round_trip(version, dtype, gains):
    msg, img, bearings, g = _ping(version, dtype, gains)
    p = oc.parse_ping(msg)
    assert p.version == version
    assert p.image.dtype == dtype
    np.testing.assert_array_equal(p.image, img)
    np.testing.assert_allclose(np.rad2deg(p.bearings), bearings, atol=0.005)
    assert p.range_resolution == 0.01
    if gains:
        np.testing.assert_array_equal(p.gains, g)
    else:
        assert p.gains is None
    assert (p.attitude is not None) == (version == 2)


def test_decreasing_bearings_are_flipped():
    img = np.arange(3 * 4, dtype=np.uint8).reshape(3, 4)
    p = oc.parse_ping(oc.encode_ping(img, np.array([30.0, 10.0, -10.0, -30.0]), 0.1))
    assert np.all(np.diff(p.bearings) > 0)
    np.testing.assert_array_equal(p.image, img[:, ::-1])
    g = oc.ping_geometry(p)
    assert g.layout == "polar" and g.image_shape() == (3, 4)
    np.testing.assert_allclose(g.ranges(), (np.arange(3) + 0.5) * 0.1)
    assert g.azimuth_fov == pytest.approx(math.radians(80.0))


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda m: m[:10], "too short"),
        (lambda m: b"\x00\x00" + m[2:], "not an Oculus message"),
        (lambda m: m[:-1], "truncated ping"),
        (lambda m: m[:150], "truncated ping"),
        (lambda m: m[:6] + struct.pack("<H", 0x22) + m[8:], "not a SimplePingResult"),
        (lambda m: m[:8] + struct.pack("<H", 7) + m[10:], "unknown SimplePingResult version"),
    ],
)
def test_bad_pings_raise(mutate, match):
    msg, *_ = _ping(2)
    with pytest.raises(RecordingError, match=match):
        oc.parse_ping(mutate(msg))


def test_inconsistent_image_size_raises():
    msg, *_ = _ping(1)
    off = oc.PING1_SIZE - 12  # imageOffset, imageSize, messageSize
    bad = bytearray(msg)
    struct.pack_into("<I", bad, off + 4, 5)
    with pytest.raises(RecordingError, match="image size 5 does not match"):
        oc.parse_ping(bytes(bad))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=400))
def test_fuzz_random_bytes_only_raise_recording_error(data):
    with contextlib.suppress(RecordingError):
        oc.parse_ping(data)


@settings(max_examples=200, deadline=None)
@given(
    version=st.sampled_from([1, 2]),
    edits=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=6),
    cut=st.integers(0, 500),
)
def test_fuzz_mutated_pings_only_raise_recording_error(version, edits, cut):
    msg, *_ = _ping(version, np.uint16, gains=True, n_r=6, n_b=5)
    buf = bytearray(msg[: max(cut, 0)] if cut < len(msg) else msg)
    for pos, val in edits:
        if pos < len(buf):
            buf[pos] = val
    try:
        p = oc.parse_ping(bytes(buf))
    except RecordingError:
        return
    # whatever decodes is self-consistent
    assert p.image.shape == (p.n_ranges, p.n_beams)
    assert p.bearings.shape == (p.n_beams,)


def _items(n=5, version=2, dtype=np.uint8):
    return [
        (100.0 + 0.1 * i, _ping(version, dtype, gains=i % 2 == 1, seed=i, pid=i)[0])
        for i in range(n)
    ]


@pytest.mark.parametrize(("packed", "compress"), [(False, False), (True, False), (False, True)])
def test_v1_log_round_trip(tmp_path, packed, compress):
    items = _items()
    p = tmp_path / "a.oculus"
    oc.write_oculus_log_v1(p, items, packed=packed, compress=compress, created=42.0)
    log = oc.read_oculus_log(p)
    assert log.version == 1 and log.created == 42.0
    np.testing.assert_array_equal(log.times, [t for t, _ in items])
    for ping, (_, m) in zip(log.pings, items, strict=True):
        np.testing.assert_array_equal(ping.image, oc.parse_ping(m).image)
    assert [p.ping_id for p in log.pings] == list(range(5))


def test_v2_log_round_trip(tmp_path):
    items = _items(version=1, dtype=np.uint16)
    p = tmp_path / "b.oculus"
    oc.write_oculus_log_v2(p, items)
    log = oc.read_oculus_log(p)
    assert log.version == 2
    np.testing.assert_array_equal(log.times, [t for t, _ in items])
    assert all(pg.image.dtype == np.uint16 for pg in log.pings)


def test_truncated_and_corrupt_v1_logs_warn_and_keep_the_rest(tmp_path):
    items = _items(6)
    p = tmp_path / "c.oculus"
    oc.write_oculus_log_v1(p, items)
    data = p.read_bytes()
    p.write_bytes(data[:-50])
    with pytest.warns(UserWarning, match="truncated tail; kept 5 ping"):
        log = oc.read_oculus_log(p)
    assert log.stats.truncated and len(log.pings) == 5
    # clobber the second item's header magic: the reader resynchronises on the third
    bad = bytearray(data)
    second = data.find(struct.pack("<I", oc.LOG_ITEM_MAGIC), 60)
    bad[second : second + 4] = b"\x00\x00\x00\x00"
    p.write_bytes(bytes(bad))
    with pytest.warns(UserWarning, match="unreadable byte"):
        log = oc.read_oculus_log(p)
    assert len(log.pings) == 5 and log.stats.skipped_bytes > 0


def test_unreadable_logs_raise(tmp_path):
    p = tmp_path / "x.oculus"
    p.write_bytes(b"hello world, not a log")
    with pytest.raises(RecordingError, match="not an Oculus log"):
        oc.read_oculus_log(p)
    hdr = struct.pack("<II16sHH4xqd", oc.LOG_FILE_MAGIC, 48, b"Oculus", 1, 1, 7, 0.0)
    p.write_bytes(hdr)
    with pytest.raises(RecordingError, match="encrypted"):
        oc.read_oculus_log(p)
    p.write_bytes(struct.pack("<II", oc.LOG_FILE_MAGIC, 13) + b"\x00" * 40)
    with pytest.raises(RecordingError, match="unknown Oculus log header size 13"):
        oc.read_oculus_log(p)
    p.write_bytes(hdr[:26] + struct.pack("<H", 0) + hdr[28:])
    with pytest.raises(RecordingError, match="no decodable sonar ping"):
        oc.read_oculus_log(p)
    with pytest.raises(RecordingError, match="no such file"):
        oc.read_oculus_log(tmp_path / "missing.oculus")


@pytest.mark.filterwarnings("ignore::UserWarning")
@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(cut=st.integers(0, 3000), flips=st.lists(st.integers(0, 3000), max_size=8))
def test_fuzz_v1_logs(tmp_path, cut, flips):
    p = tmp_path / "f.oculus"
    oc.write_oculus_log_v1(p, _items(3))
    data = bytearray(p.read_bytes()[:cut] if cut else p.read_bytes())
    for f in flips:
        if f < len(data):
            data[f] ^= 0xA5
    p.write_bytes(bytes(data))
    try:
        log = oc.read_oculus_log(p)
    except RecordingError:
        return
    assert len(log.pings) == log.times.size


def test_read_oculus_with_trajectory(tmp_path):
    items = _items(5)
    p = tmp_path / "d.oculus"
    oc.write_oculus_log_v1(p, items)
    traj = tmp_path / "traj.tum"
    traj.write_text("100.0 0 0 0 0 0 0 1\n100.25 1 0 0 0 0 0 1\n")
    with pytest.warns(UserWarning, match="2 outside the trajectory"):
        ds = oc.read_oculus(p, trajectory=traj)
    assert [f.timestamp for f in ds.acoustic.frames] == [100.0, 100.1, 100.2]
    np.testing.assert_allclose([f.pose[0, 3] for f in ds.acoustic.frames], [0.0, 0.4, 0.8])
    assert ds.metadata["import"]["outside_trajectory"] == 2
    ds = oc.read_oculus(p, identity_poses=True)
    assert len(ds.acoustic.frames) == 5
    assert "identity" in ds.metadata["import"]["poses"]
    with pytest.raises(RecordingError, match="carries no poses"):
        oc.read_oculus(p)
    # max_frames counts the frames kept, after those without a pose are dropped
    late = tmp_path / "late.tum"  # the trajectory starts at the third ping
    late.write_text("100.2 0 0 0 0 0 0 1\n101.0 1 0 0 0 0 0 1\n")
    with pytest.warns(UserWarning, match="outside the trajectory"):
        ds = oc.read_oculus(p, trajectory=late, max_frames=2)
    assert [f.timestamp for f in ds.acoustic.frames] == [100.2, 100.3]


def test_a_log_without_frequency_imports(tmp_path):
    from sonar_mast3r.io.native import read_native, write_native

    msg = oc.encode_ping(np.zeros((12, 8), np.uint8), np.linspace(-65, 65, 8), 0.01, frequency=0)
    p = tmp_path / "f0.oculus"
    oc.write_oculus_log_v1(p, [(1.0, msg), (1.1, msg)])
    ds = oc.read_oculus(p, identity_poses=True)
    assert ds.acoustic.geometry.frequency_hz is None  # not recorded, not 0 Hz
    back = read_native(write_native(ds, tmp_path / "ds"))
    assert back.acoustic.geometry.frequency_hz is None and len(back.acoustic.frames) == 2


@pytest.mark.filterwarnings("ignore::UserWarning")
@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    rows=st.lists(
        st.tuples(
            st.one_of(st.none(), st.floats(), st.text(max_size=3)),
            st.one_of(st.binary(max_size=300), st.integers(-(2**63), 2**63 - 1), st.none()),
        ),
        max_size=5,
    )
)
def test_fuzz_v2_logs(tmp_path, rows):
    import sqlite3

    p = tmp_path / "g.oculus"
    p.unlink(missing_ok=True)
    con = sqlite3.connect(p)
    con.execute("CREATE TABLE data (id INTEGER PRIMARY KEY, timestamp, payload BLOB)")
    good = _ping(2, n_r=3, n_b=3)[0]
    con.executemany("INSERT INTO data (timestamp, payload) VALUES (?, ?)", [*rows, (1.0, good)])
    con.commit()
    con.close()
    log = oc.read_oculus_log(p)  # the one good row always decodes
    assert len(log.pings) >= 1 and np.all(np.isfinite(log.times))


def test_cli_imports_an_oculus_log(tmp_path):
    from sonar_mast3r.cli.main import main
    from sonar_mast3r.io.native import read_native

    p = tmp_path / "e.oculus"
    items = _items(4)
    oc.write_oculus_log_v1(p, items)
    out = tmp_path / "ds"
    with pytest.raises(SystemExit) as exc:
        main(["import", str(p), "--out", str(out)])
    assert exc.value.code == 2  # no poses: a clear error, nothing written
    assert not out.exists()
    with pytest.raises(SystemExit) as exc:
        main(["import", str(p), "--out", str(out), "--identity-poses"])
    assert exc.value.code in (0, None)
    ds = read_native(out)
    assert len(ds.acoustic.frames) == 4
    for f, (_, m) in zip(ds.acoustic.frames, items, strict=True):
        np.testing.assert_array_equal(f.image, oc.parse_ping(m).image)
    # bad options: a typed error before the log is read, nothing written
    for bad in (
        ["--elevation-aperture", "0"],
        ["--elevation-aperture", "-5"],
        ["--max-tf-gap", "0"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(["import", str(p), "--out", str(tmp_path / "bad"), "--identity-poses", *bad])
        assert exc.value.code == 2 and not (tmp_path / "bad").exists()


def test_corpus_replays():
    """Every corpus file either decodes (``ok_*``) or raises RecordingError (``err_*``)."""
    files = sorted(CORPUS.glob("*"))
    assert len(files) >= 6
    for f in files:
        if f.suffix == ".ping":

            def read(path=f):
                return oc.parse_ping(path.read_bytes(), str(path))
        else:

            def read(path=f):
                return oc.read_oculus_log(path)

        if f.name.startswith("ok_"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                assert read() is not None
        else:
            with pytest.raises(RecordingError), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                read()


def regenerate_corpus(dest: Path = CORPUS) -> None:
    """Write the fuzz corpus (run ``python -m tests.io.test_oculus`` after a format change)."""
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "ok_v1_8bit.ping").write_bytes(_ping(1, np.uint8, n_r=4, n_b=4)[0])
    (dest / "ok_v2_16bit_gain.ping").write_bytes(_ping(2, np.uint16, True, n_r=4, n_b=4)[0])
    (dest / "err_truncated.ping").write_bytes(_ping(2, n_r=4, n_b=4)[0][:-3])
    (dest / "err_bad_dsize.ping").write_bytes(_bad_dsize())
    items = [(1.0 + i, _ping(2, n_r=4, n_b=4, seed=i)[0]) for i in range(2)]
    oc.write_oculus_log_v1(dest / "ok_log_aligned.oculus", items)
    oc.write_oculus_log_v1(
        dest / "ok_log_packed_qcompress.oculus", items, packed=True, compress=True
    )
    oc.write_oculus_log_v2(dest / "ok_log_v2.oculus", items)
    good = (dest / "ok_log_aligned.oculus").read_bytes()
    (dest / "ok_log_truncated.oculus").write_bytes(good[: len(good) - 20])
    (dest / "err_log_header_only.oculus").write_bytes(good[:48])
    (dest / "err_log_garbage.oculus").write_bytes(bytes(range(256)))


def _bad_dsize() -> bytes:
    msg = bytearray(_ping(2, n_r=4, n_b=4)[0])
    # dataSize sits after the 8 doubles that follow pingId/status in the v2 struct
    off = oc._HEADER.size + oc._FIRE2.size + 8 + 64
    msg[off] = 9
    return bytes(msg)


if __name__ == "__main__":
    regenerate_corpus()
