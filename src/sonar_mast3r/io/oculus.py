"""Blueprint Subsea Oculus sonar data: ping messages and ``.oculus`` log files.

Our own reader of the public Oculus SDK structures (little-endian, byte-packed):

* ``OculusMessageHeader`` (16 bytes): id ``0x4f53``, source / destination device, message
  id, message version, payload size (bytes after this header), spare.
* ``OculusSimplePingResult`` (message ``0x23`` version 1, 122 bytes) and
  ``OculusSimplePingResult2`` (version 2, 202 bytes): the fire settings echoed back, ping id,
  frequency, speed of sound, range resolution, ``nRanges``, ``nBeams``, the image offset and
  size. An ``int16`` bearing table (0.01 degree units) follows the structure; the image
  (``nRanges`` rows of ``nBeams`` 8/16/32-bit samples, row 0 nearest) starts at
  ``imageOffset``. With the fire flag "send gain" (bit 2) each row starts with a 4-byte
  float32 gain, which :func:`parse_ping` strips into :attr:`OculusPing.gains`.

``.oculus`` logs come in two versions (:func:`read_oculus_log` tells them apart):

* v1, binary (Oculus ViewPoint): a file header (magic ``0x11223344``, its own size, source
  name, version, encryption, key, creation time) then items (magic ``0xaabbccdd``, header
  size, record type, version, time, compression, original and payload sizes) each followed
  by its payload. Record type 10 holds one raw Oculus message; compression 1 is Qt's
  ``qCompress`` (4-byte big-endian length + zlib). The header sizes stored in the file pick
  between the naturally aligned (48 / 40 bytes) and the packed (44 / 30 bytes) layouts.
* v2, an SQLite database whose ``data`` table holds one raw Oculus message per row (BLOB)
  with a time column.

Sonar frame convention of the pings (as for ``acoustic_msgs/SonarImage``): x forward along
the beam at bearing 0, y to starboard (positive bearings), z down; so azimuth = bearing and
the polar image columns are sorted by increasing bearing.
"""

from __future__ import annotations

import math
import mmap
import sqlite3
import struct
import warnings
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.sonar import SonarGeometry

OCULUS_ID = 0x4F53
MSG_SIMPLE_FIRE = 0x15
MSG_PING_RESULT = 0x22
MSG_SIMPLE_PING_RESULT = 0x23

LOG_FILE_MAGIC = 0x11223344
LOG_ITEM_MAGIC = 0xAABBCCDD
RT_OCULUS_SONAR = 10
SQLITE_MAGIC = b"SQLite format 3\x00"

FLAG_RANGE_METRES = 0x01
FLAG_16BIT = 0x02
FLAG_SEND_GAIN = 0x04
FLAG_SIMPLE = 0x08

_HEADER = struct.Struct("<HHHHHIH")  # 16
_FIRE1 = struct.Struct("<BBBBBdddd")  # 37 -> 53 with the header
_FIRE2 = struct.Struct("<BBBBBddddI32x")  # 73 -> 89 (extFlags, 8 reserved uint32)
_PING1 = struct.Struct("<IIddddIBdHHIII")  # 69 -> 122
_PING2 = struct.Struct("<II8dBdHH16xIII")  # 113 -> 202
PING1_SIZE = _HEADER.size + _FIRE1.size + _PING1.size
PING2_SIZE = _HEADER.size + _FIRE2.size + _PING2.size
_DATA_BYTES = {0: 1, 1: 2, 2: 3, 3: 4}
_SAMPLE_DTYPES = {1: np.dtype("<u1"), 2: np.dtype("<u2"), 4: np.dtype("<u4")}

# v1 log structures, naturally aligned (as compiled by the vendor) and packed
_LOG_HEADER_ALIGNED = struct.Struct("<II16sHH4xqd")  # 48
_LOG_HEADER_PACKED = struct.Struct("<II16sHHqd")  # 44
_LOG_ITEM_ALIGNED = struct.Struct("<IIHH4xdH2xII4x")  # 40
_LOG_ITEM_PACKED = struct.Struct("<IIHHdHII")  # 30

#: Largest message we accept (a 1024-beam x 4096-range 32-bit ping is 16 MiB).
MAX_MESSAGE_BYTES = 64 * 1024 * 1024


@dataclass(eq=False)
class OculusPing:
    """One decoded ``SimplePingResult`` (v1 or v2)."""

    version: int
    ping_id: int
    image: np.ndarray
    """(n_ranges, n_beams) uint8 / uint16 / uint32, row 0 nearest, columns by increasing bearing."""
    bearings: np.ndarray
    """(n_beams,) float64 radians, increasing."""
    range_resolution: float
    """Metres per range row."""
    gains: np.ndarray | None = None
    """(n_ranges,) float32 per-row gains when the sonar sent them, else None."""
    frequency: float = 0.0
    speed_of_sound: float = 0.0
    ping_start_time: float = 0.0
    """v1: sonar clock counter; v2: seconds since sonar power-up."""
    master_mode: int = 0
    flags: int = 0
    range_setting: float = 0.0
    gain_percent: float = 0.0
    temperature: float = 0.0
    pressure: float = 0.0
    attitude: tuple[float, float, float] | None = None
    """(heading, pitch, roll) degrees from v2 pings, else None."""

    @property
    def n_ranges(self) -> int:
        return int(self.image.shape[0])

    @property
    def n_beams(self) -> int:
        return int(self.image.shape[1])


def _fail(source: str, problem: str) -> RecordingError:
    return RecordingError(f"{source}: {problem}")


def message_header(buf: bytes | memoryview, source: str = "<oculus message>") -> tuple:
    """Decode an ``OculusMessageHeader``.

    Returns ``(oculus_id, src, dst, msg_id, version, payload_size, spare)``.
    """
    if len(buf) < _HEADER.size:
        raise _fail(source, f"{len(buf)} bytes is too short for an Oculus message header")
    head = _HEADER.unpack_from(buf, 0)
    if head[0] != OCULUS_ID:
        raise _fail(source, f"not an Oculus message (id 0x{head[0]:04x}, expected 0x4f53)")
    return head


def is_ping_message(buf: bytes | memoryview) -> bool:
    """True if ``buf`` starts with an Oculus header of a SimplePingResult (no full check)."""
    if len(buf) < _HEADER.size:
        return False
    head = _HEADER.unpack_from(buf, 0)
    return head[0] == OCULUS_ID and head[3] == MSG_SIMPLE_PING_RESULT


def parse_ping(buf: bytes | memoryview, source: str = "<oculus message>") -> OculusPing:
    """Decode a raw ``SimplePingResult`` message (header included) into an :class:`OculusPing`.

    Every size and offset in the message is checked against the buffer: a truncated or
    corrupt message raises :class:`RecordingError`, never reads out of bounds.
    """
    buf = memoryview(buf).cast("B") if not isinstance(buf, bytes) else buf
    head = message_header(buf, source)
    _, _, _, msg_id, version, payload_size, _ = head
    if msg_id != MSG_SIMPLE_PING_RESULT:
        raise _fail(source, f"message id 0x{msg_id:02x} is not a SimplePingResult (0x23)")
    if version == 2:
        size = PING2_SIZE
    elif version in (0, 1):
        size = PING1_SIZE
    else:
        raise _fail(source, f"unknown SimplePingResult version {version} (known: 1, 2)")
    if len(buf) < size:
        raise _fail(source, f"truncated ping: {len(buf)} bytes, the v{version} header needs {size}")
    if _HEADER.size + payload_size > len(buf):
        raise _fail(
            source,
            f"truncated ping: header says {_HEADER.size + payload_size} bytes, got {len(buf)}",
        )
    o = _HEADER.size
    if version == 2:
        master, _rate, _net, _gamma, flags, rng, gain, _sos, _sal, _ext = _FIRE2.unpack_from(buf, o)
        o += _FIRE2.size
        (
            ping_id,
            _status,
            freq,
            temp,
            press,
            heading,
            pitch,
            roll,
            sos_used,
            t_start,
            dsize,
            res,
            n_ranges,
            n_beams,
            img_off,
            img_size,
            _msg_size,
        ) = _PING2.unpack_from(buf, o)
        attitude = (heading, pitch, roll)
    else:
        master, _rate, _net, _gamma, flags, rng, gain, _sos, _sal = _FIRE1.unpack_from(buf, o)
        o += _FIRE1.size
        (
            ping_id,
            _status,
            freq,
            temp,
            press,
            sos_used,
            t_start,
            dsize,
            res,
            n_ranges,
            n_beams,
            img_off,
            img_size,
            _msg_size,
        ) = _PING1.unpack_from(buf, o)
        attitude = None
    if dsize not in _DATA_BYTES:
        raise _fail(source, f"unknown sample size code {dsize} (known: 0-3 = 8/16/24/32 bit)")
    nbytes = _DATA_BYTES[dsize]
    if nbytes not in _SAMPLE_DTYPES:
        raise _fail(source, "24-bit Oculus samples are not supported (use 8, 16 or 32 bit)")
    if n_ranges == 0 or n_beams == 0:
        raise _fail(source, f"empty ping image ({n_ranges} ranges x {n_beams} beams)")
    if not (math.isfinite(res) and res > 0):
        raise _fail(source, f"invalid range resolution {res!r} m")
    if size + 2 * n_beams > len(buf):
        raise _fail(source, "truncated ping: the bearing table runs past the end of the message")
    gain_bytes = 4 if flags & FLAG_SEND_GAIN else 0
    stride = n_beams * nbytes + gain_bytes
    if img_size != stride * n_ranges:
        raise _fail(
            source,
            f"image size {img_size} does not match {n_ranges} ranges x {n_beams} beams x "
            f"{nbytes} bytes{' + 4-byte row gains' if gain_bytes else ''} = {stride * n_ranges}",
        )
    if img_off < size or img_off + img_size > len(buf):
        raise _fail(
            source,
            f"image bytes [{img_off}, {img_off + img_size}) lie outside the "
            f"{len(buf)}-byte message",
        )
    bearings = np.frombuffer(buf, dtype="<i2", count=n_beams, offset=size).astype(np.float64)
    bearings = np.deg2rad(bearings / 100.0)
    raw = np.frombuffer(buf, dtype=np.uint8, count=img_size, offset=img_off).reshape(
        n_ranges, stride
    )
    gains = None
    if gain_bytes:
        gains = np.ascontiguousarray(raw[:, :4]).view("<f4").reshape(n_ranges).astype(np.float32)
        raw = raw[:, 4:]
    image = np.ascontiguousarray(raw).view(_SAMPLE_DTYPES[nbytes]).reshape(n_ranges, n_beams)
    image = image.astype(_SAMPLE_DTYPES[nbytes].newbyteorder("="), copy=True)
    if n_beams > 1 and np.all(np.diff(bearings) < 0):
        bearings = bearings[::-1].copy()
        image = image[:, ::-1].copy()
    elif n_beams > 1 and not np.all(np.diff(bearings) > 0):
        raise _fail(source, "bearing table is not strictly monotonic")
    return OculusPing(
        version=2 if version == 2 else 1,
        ping_id=int(ping_id),
        image=image,
        bearings=bearings,
        range_resolution=float(res),
        gains=gains,
        frequency=float(freq),
        speed_of_sound=float(sos_used),
        ping_start_time=float(t_start),
        master_mode=int(master),
        flags=int(flags),
        range_setting=float(rng),
        gain_percent=float(gain),
        temperature=float(temp),
        pressure=float(press),
        attitude=attitude,
    )


def encode_ping(
    image: np.ndarray,
    bearings_deg: np.ndarray,
    range_resolution: float,
    *,
    version: int = 2,
    ping_id: int = 0,
    gains: np.ndarray | None = None,
    frequency: float = 1.2e6,
    speed_of_sound: float = 1500.0,
    ping_start_time: float = 0.0,
    master_mode: int = 2,
    range_setting: float | None = None,
    gain_percent: float = 50.0,
) -> bytes:
    """Encode a ``SimplePingResult`` message (the inverse of :func:`parse_ping`).

    ``image``: (n_ranges, n_beams) uint8 / uint16 / uint32; ``bearings_deg``: (n_beams,)
    degrees (stored at 0.01 degree); ``gains``: optional (n_ranges,) float32 row gains. Used
    to write test recordings and to re-emit pings.
    """
    image = np.asarray(image)
    n_ranges, n_beams = image.shape
    nbytes = image.dtype.itemsize
    code = {1: 0, 2: 1, 4: 3}[nbytes]
    flags = FLAG_RANGE_METRES | FLAG_SIMPLE | (FLAG_16BIT if nbytes == 2 else 0)
    if gains is not None:
        flags |= FLAG_SEND_GAIN
    size = PING2_SIZE if version == 2 else PING1_SIZE
    bearing_bytes = np.round(np.asarray(bearings_deg, dtype=np.float64) * 100).astype("<i2")
    rows = image.astype(image.dtype.newbyteorder("<")).view(np.uint8).reshape(n_ranges, -1)
    if gains is not None:
        g = np.asarray(gains, dtype="<f4").reshape(n_ranges, 1).view(np.uint8)
        rows = np.concatenate([g, rows], axis=1)
    img = rows.tobytes()
    img_off = size + 2 * n_beams
    total = img_off + len(img)
    rng = float(range_setting if range_setting is not None else n_ranges * range_resolution)
    head = _HEADER.pack(OCULUS_ID, 0, 0, MSG_SIMPLE_PING_RESULT, version, total - _HEADER.size, 0)
    if version == 2:
        fire = _FIRE2.pack(master_mode, 0, 0xFF, 0xFF, flags, rng, gain_percent, 0.0, 0.0, 0)
        ping = _PING2.pack(
            ping_id,
            0,
            frequency,
            20.0,
            0.0,
            0.0,
            0.0,
            0.0,
            speed_of_sound,
            ping_start_time,
            code,
            range_resolution,
            n_ranges,
            n_beams,
            img_off,
            len(img),
            total,
        )
    else:
        fire = _FIRE1.pack(master_mode, 0, 0xFF, 0xFF, flags, rng, gain_percent, 0.0, 0.0)
        ping = _PING1.pack(
            ping_id,
            0,
            frequency,
            20.0,
            0.0,
            speed_of_sound,
            int(ping_start_time) & 0xFFFFFFFF,
            code,
            range_resolution,
            n_ranges,
            n_beams,
            img_off,
            len(img),
            total,
        )
    return head + fire + ping + bearing_bytes.tobytes() + img


def ping_geometry(
    ping: OculusPing, elevation_aperture: float = math.radians(20.0)
) -> SonarGeometry:
    """Polar :class:`SonarGeometry` of a ping (explicit bearing table, uniform range bins)."""
    b = ping.bearings
    step = float(np.median(np.diff(b))) if b.size > 1 else math.radians(1.0)
    max_range = ping.n_ranges * ping.range_resolution
    return SonarGeometry(
        min_range=min(0.1, 0.5 * max_range),
        max_range=max_range,
        n_beams=ping.n_beams,
        n_ranges=ping.n_ranges,
        azimuth_fov=float(b[-1] - b[0] + step),
        elevation_aperture=elevation_aperture,
        layout="polar",
        frequency_hz=ping.frequency if ping.frequency > 0 else None,  # 0: not logged
        model="Oculus",
        beam_angles_table=b.copy(),
    )


def same_geometry(a: SonarGeometry, b: SonarGeometry) -> bool:
    """True if two polar geometries index the same beams and range bins."""
    if (a.n_beams, a.n_ranges) != (b.n_beams, b.n_ranges):
        return False
    return bool(
        np.allclose(a.beam_angles(), b.beam_angles(), atol=1e-6)
        and np.allclose(a.ranges(), b.ranges(), atol=1e-6)
    )


# ---------------------------------------------------------------------------------------
# log files


@dataclass
class LogStats:
    """What :func:`read_oculus_log` skipped, for the import report."""

    items: int = 0
    pings: int = 0
    other_items: int = 0
    """Items of another record type or Oculus messages that are not pings (e.g. fire echoes)."""
    bad_pings: int = 0
    """Items that looked like pings but failed to decode (corrupt)."""
    skipped_bytes: int = 0
    """Bytes skipped while resynchronising on the next item header after corruption."""
    truncated: bool = False
    problems: list[str] = field(default_factory=list)

    def note(self, problem: str) -> None:
        if len(self.problems) < 20:
            self.problems.append(problem)


@dataclass
class OculusLog:
    """Pings of one ``.oculus`` log with their log times (seconds, as stored)."""

    path: Path
    version: int
    times: np.ndarray
    pings: list[OculusPing]
    stats: LogStats
    created: float | None = None


def read_oculus_log(path: str | Path) -> OculusLog:
    """Read every ping of a v1 (binary) or v2 (SQLite) ``.oculus`` log.

    Corrupt items are skipped and counted (``stats``), a truncated tail is reported; a file
    with no decodable ping, an encrypted file or an unknown layout raises
    :class:`RecordingError`. A warning summarises anything skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    with path.open("rb") as fh:
        magic = fh.read(16)
    if magic.startswith(SQLITE_MAGIC):
        log = _read_v2(path)
    elif len(magic) >= 4 and struct.unpack_from("<I", magic)[0] == LOG_FILE_MAGIC:
        log = _read_v1(path)
    else:
        raise RecordingError(
            f"{path}: not an Oculus log (neither the v1 magic 0x11223344 nor an SQLite v2 file)"
        )
    st = log.stats
    if not log.pings:
        detail = f" ({'; '.join(st.problems[:3])})" if st.problems else ""
        raise RecordingError(f"{path}: no decodable sonar ping in the log{detail}")
    skipped = st.bad_pings + (1 if st.truncated else 0)
    if skipped or st.skipped_bytes:
        warnings.warn(
            f"{path}: skipped {st.bad_pings} corrupt ping(s), {st.skipped_bytes} unreadable "
            f"byte(s){', truncated tail' if st.truncated else ''}; kept {st.pings} ping(s)",
            stacklevel=2,
        )
    return log


def _decode_item_payload(payload: bytes, compression: int, original: int, where: str) -> bytes:
    if compression == 0:
        return payload
    if compression == 1:
        if len(payload) < 4:
            raise _fail(where, "qCompress payload shorter than its 4-byte length prefix")
        n = struct.unpack_from(">I", payload)[0]
        if n > MAX_MESSAGE_BYTES:
            raise _fail(where, f"qCompress payload claims {n} bytes")
        try:
            out = zlib.decompress(payload[4:])
        except zlib.error as exc:
            raise _fail(where, f"corrupt compressed payload ({exc})") from None
        if len(out) != n:
            raise _fail(where, f"decompressed {len(out)} bytes, expected {n}")
        return out
    raise _fail(where, f"unknown item compression {compression}")


def _read_v1(path: Path) -> OculusLog:
    # memory-mapped: logs reach gigabytes; only the items being decoded are copied
    with path.open("rb") as fh:
        if path.stat().st_size < 8:
            raise RecordingError(f"{path}: truncated Oculus log header")
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return _parse_v1(path, data)


def _parse_v1(path: Path, data) -> OculusLog:
    stats = LogStats()
    if len(data) < 8:
        raise RecordingError(f"{path}: truncated Oculus log header")
    size_header = struct.unpack_from("<I", data, 4)[0]
    if size_header == _LOG_HEADER_ALIGNED.size:
        fmt = _LOG_HEADER_ALIGNED
    elif size_header == _LOG_HEADER_PACKED.size:
        fmt = _LOG_HEADER_PACKED
    else:
        raise RecordingError(
            f"{path}: unknown Oculus log header size {size_header} (known: 48 aligned, 44 packed)"
        )
    if len(data) < fmt.size:
        raise RecordingError(f"{path}: truncated Oculus log header")
    _magic, _size, _source, _version, encryption, _key, created = fmt.unpack_from(data, 0)
    if encryption != 0:
        raise RecordingError(f"{path}: the log is encrypted (mode {encryption}); cannot decode it")
    times: list[float] = []
    pings: list[OculusPing] = []
    item_magic = struct.pack("<I", LOG_ITEM_MAGIC)
    pos = size_header
    n = len(data)
    while pos < n:
        if n - pos < 8:
            stats.truncated = True
            stats.note(f"{n - pos} trailing bytes at offset {pos}")
            break
        magic, isize = struct.unpack_from("<II", data, pos)
        if magic != LOG_ITEM_MAGIC or isize not in (_LOG_ITEM_ALIGNED.size, _LOG_ITEM_PACKED.size):
            nxt = data.find(item_magic, pos + 1)
            stats.note(f"corrupt item header at offset {pos}")
            stats.bad_pings += 1 if magic == LOG_ITEM_MAGIC else 0
            stats.skipped_bytes += (nxt if nxt >= 0 else n) - pos
            if nxt < 0:
                break
            pos = nxt
            continue
        fmt_i = _LOG_ITEM_ALIGNED if isize == _LOG_ITEM_ALIGNED.size else _LOG_ITEM_PACKED
        if n - pos < fmt_i.size:
            stats.truncated = True
            stats.note(f"truncated item header at offset {pos}")
            break
        _m, _s, rtype, _ver, t, comp, original, psize = fmt_i.unpack_from(data, pos)
        start = pos + fmt_i.size
        if psize > MAX_MESSAGE_BYTES:
            stats.note(f"item at offset {pos} claims {psize} payload bytes")
            nxt = data.find(item_magic, pos + 1)
            stats.bad_pings += 1
            stats.skipped_bytes += (nxt if nxt >= 0 else n) - pos
            if nxt < 0:
                break
            pos = nxt
            continue
        if start + psize > n:
            stats.truncated = True
            stats.bad_pings += 1 if rtype == RT_OCULUS_SONAR else 0
            stats.note(f"item at offset {pos} is cut off ({n - start} of {psize} payload bytes)")
            break
        stats.items += 1
        payload = data[start : start + psize]
        pos = start + psize
        if rtype != RT_OCULUS_SONAR:
            stats.other_items += 1
            continue
        where = f"{path} item at offset {start - fmt_i.size}"
        try:
            msg = _decode_item_payload(payload, comp, original, where)
            if not is_ping_message(msg):
                stats.other_items += 1
                continue
            ping = parse_ping(msg, where)
        except RecordingError as exc:
            stats.bad_pings += 1
            stats.note(str(exc))
            continue
        if not math.isfinite(t):
            stats.bad_pings += 1
            stats.note(f"{where}: non-finite item time")
            continue
        times.append(float(t))
        pings.append(ping)
        stats.pings += 1
    return OculusLog(path, 1, np.asarray(times, dtype=np.float64), pings, stats, float(created))


def _read_v2(path: Path) -> OculusLog:
    stats = LogStats()
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise RecordingError(f"{path}: cannot open the SQLite log ({exc})") from None
    try:
        try:
            cols = con.execute("PRAGMA table_info(data)").fetchall()
        except sqlite3.DatabaseError as exc:
            raise RecordingError(f"{path}: corrupt SQLite log ({exc})") from None
        if not cols:
            raise RecordingError(f"{path}: SQLite file has no 'data' table; not an Oculus v2 log")
        names = [c[1] for c in cols]
        ctypes = {c[1]: (c[2] or "").upper() for c in cols}
        blob = next((c for c in names if c.lower() in ("payload", "data", "message", "blob")), None)
        if blob is None:
            blob = next((c for c in reversed(names) if "BLOB" in ctypes[c]), names[-1])
        tcol = next((c for c in names if "time" in c.lower() or "stamp" in c.lower()), None)
        order = next((c for c in names if c.lower() in ("id", "entryid", "entry_id")), "rowid")
        tsel = f'"{tcol}"' if tcol else "NULL"
        query = f'SELECT {tsel}, "{blob}" FROM data ORDER BY "{order}"'
        times: list[float] = []
        pings: list[OculusPing] = []
        try:
            for i, (t, payload) in enumerate(_rows(con, query)):
                stats.items += 1
                if not isinstance(payload, bytes | memoryview) or not is_ping_message(payload):
                    stats.other_items += 1
                    continue
                where = f"{path} data row {i}"
                try:
                    ping = parse_ping(bytes(payload), where)
                except RecordingError as exc:
                    stats.bad_pings += 1
                    stats.note(str(exc))
                    continue
                tt = float(t) if isinstance(t, int | float) else float("nan")
                if not math.isfinite(tt):
                    tt = ping.ping_start_time  # no usable row time: the sonar's own clock
                times.append(tt)
                pings.append(ping)
                stats.pings += 1
        except sqlite3.DatabaseError as exc:
            stats.truncated = True
            stats.note(f"SQLite error after {stats.items} rows: {exc}")
        return OculusLog(path, 2, np.asarray(times, dtype=np.float64), pings, stats)
    finally:
        con.close()


def _rows(con: sqlite3.Connection, query: str) -> Iterator[tuple]:
    cur = con.execute(query)
    while True:
        batch = cur.fetchmany(256)
        if not batch:
            return
        yield from batch


# ---------------------------------------------------------------------------------------
# log -> dataset


def read_oculus(
    path: str | Path,
    *,
    trajectory: str | Path | None = None,
    identity_poses: bool = False,
    time_offset: float = 0.0,
    max_gap: float | None = 1.0,
    elevation_aperture: float = math.radians(20.0),
    max_frames: int | None = None,
    stride: int = 1,
):
    """Import an ``.oculus`` log as a :class:`~sonar_mast3r.io.dataset.Dataset` (sonar only).

    A log holds no poses: give ``trajectory``, a TUM file of sonar-to-world poses ``T_WS``
    (package sonar axes, same clock as the log's item times), interpolated to each ping time
    ``+ time_offset`` (pings outside its span are skipped and counted), or ask for
    ``identity_poses`` explicitly (every pose is the identity and
    ``metadata["import"]["poses"]`` says so). Pings whose geometry differs from the first
    one (range or beam count changed) are skipped and counted.
    """
    from sonar_mast3r.io.dataset import AcousticPass, Dataset
    from sonar_mast3r.io.poses import validate_pose
    from sonar_mast3r.io.sonar import SonarFrame
    from sonar_mast3r.io.sync import find_gaps, interpolate_poses, monotonic_mask, read_tum

    path = Path(path)
    if trajectory is None and not identity_poses:
        raise RecordingError(
            f"{path}: an .oculus log carries no poses; give a trajectory (TUM file of sonar "
            "poses, --trajectory) or choose identity poses explicitly (--identity-poses)"
        )
    log = read_oculus_log(path)
    t = log.times[::stride] + time_offset
    pings = log.pings[::stride]
    keep = monotonic_mask(t)
    report = {
        "source": str(path),
        "format": f"oculus-v{log.version}",
        "items": log.stats.items,
        "pings": log.stats.pings,
        "corrupt": log.stats.bad_pings,
        "other": log.stats.other_items,
        "skipped_bytes": log.stats.skipped_bytes,
        "truncated": log.stats.truncated,
        "problems": list(log.stats.problems),
        "non_monotonic": int(keep.size - keep.sum()),
        "time_offset": time_offset,
    }
    t = t[keep]
    pings = [p for p, k in zip(pings, keep, strict=True) if k]
    if trajectory is not None:
        tt, xyz, quat = read_tum(trajectory)
        T, valid = interpolate_poses(tt, xyz, quat, t, max_gap=max_gap)
        report["poses"] = f"trajectory {trajectory}"
    else:
        T = np.broadcast_to(np.eye(4), (t.size, 4, 4)).copy()
        valid = np.ones(t.size, dtype=bool)
        report["poses"] = "identity (the log has no poses)"
    report["outside_trajectory"] = int((~valid).sum())
    geometry = None
    frames = []
    changed = 0
    for ping, ts, Ti, ok in zip(pings, t, T, valid, strict=True):
        if max_frames is not None and len(frames) >= max_frames:
            break  # counts the frames kept, as the ROS importer does
        if not ok:
            continue
        g = ping_geometry(ping, elevation_aperture)
        if geometry is None:
            geometry = g
        elif not same_geometry(geometry, g):
            changed += 1
            continue
        img = ping.image if ping.image.dtype == np.uint8 else ping.image.astype(np.float32)
        pose = validate_pose(Ti, path, f"pose at t={ts:.6f}")
        frames.append(SonarFrame(image=img, timestamp=float(ts), pose=pose, index=len(frames)))
    report["geometry_changed"] = changed
    report["kept"] = len(frames)
    report["gaps"] = [[g.start, g.end] for g in find_gaps(t, "sonar")]
    if not frames:
        raise RecordingError(
            f"{path}: none of the {len(pings)} ping(s) has a pose (ping times "
            f"[{t.min() if t.size else 0:.3f}, {t.max() if t.size else 0:.3f}] s; check the "
            "trajectory's clock and the time offset)"
        )
    skipped = report["non_monotonic"] + report["outside_trajectory"] + changed
    if skipped:
        warnings.warn(
            f"{path}: skipped {skipped} ping(s) ({report['outside_trajectory']} outside the "
            f"trajectory, {report['non_monotonic']} non-monotonic, {changed} with another "
            f"geometry); kept {len(frames)}",
            stacklevel=2,
        )
    assert geometry is not None
    return Dataset(
        root=path,
        name=path.stem,
        acoustic=AcousticPass(geometry=geometry, frames=frames),
        metadata={"source": str(path), "format": report["format"], "import": report},
    )


def write_oculus_log_v1(
    path: str | Path,
    items: list[tuple[float, bytes]],
    *,
    packed: bool = False,
    compress: bool = False,
    created: float = 0.0,
) -> None:
    """Write a v1 binary ``.oculus`` log of raw Oculus messages ``[(time, message), ...]``.

    The inverse of the v1 reader (aligned or ``packed`` header layouts, optional qCompress);
    used to build test recordings and fuzz corpora.
    """
    fh_fmt = _LOG_HEADER_PACKED if packed else _LOG_HEADER_ALIGNED
    it_fmt = _LOG_ITEM_PACKED if packed else _LOG_ITEM_ALIGNED
    out = [fh_fmt.pack(LOG_FILE_MAGIC, fh_fmt.size, b"Oculus", 1, 0, 0, created)]
    for t, msg in items:
        payload = msg
        comp = 0
        if compress:
            payload = struct.pack(">I", len(msg)) + zlib.compress(msg)
            comp = 1
        out.append(
            it_fmt.pack(
                LOG_ITEM_MAGIC, it_fmt.size, RT_OCULUS_SONAR, 0, t, comp, len(msg), len(payload)
            )
        )
        out.append(payload)
    Path(path).write_bytes(b"".join(out))


def write_oculus_log_v2(path: str | Path, items: list[tuple[float, bytes]]) -> None:
    """Write a v2 (SQLite) ``.oculus`` log with a ``data(id, timestamp, type, payload)`` table."""
    con = sqlite3.connect(str(path))
    try:
        con.execute("CREATE TABLE metadata (key TEXT, value TEXT)")
        con.execute(
            "CREATE TABLE data (id INTEGER PRIMARY KEY, timestamp REAL, type INTEGER, "
            "dataSourceId INTEGER, payload BLOB)"
        )
        con.executemany(
            "INSERT INTO data (timestamp, type, dataSourceId, payload) VALUES (?, ?, 0, ?)",
            [(t, RT_OCULUS_SONAR, m) for t, m in items],
        )
        con.commit()
    finally:
        con.close()
