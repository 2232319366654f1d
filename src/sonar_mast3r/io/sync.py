"""Time synchronisation of sensor streams and TF pose interpolation.

Recordings hold sonar pings, camera images and poses (ROS TF) at different rates and on
clocks that may be offset. This module gives each sensor sample a pose at its own timestamp:

* :func:`quat_to_matrix`, :func:`matrix_to_quat`, :func:`slerp`: rotation helpers; quaternions
  are ``(x, y, z, w)`` (the ROS order), unit norm.
* :func:`interpolate_poses`: poses of a sampled trajectory at query times, linear in
  translation and SLERP in rotation, *only* inside the sampled time span and across gaps no
  longer than ``max_gap``; other queries are reported invalid, never extrapolated.
* :class:`TransformBuffer`: a TF tree (static and time-varying edges) that composes the
  transform from a base frame to any frame at given times.
* :func:`find_gaps`: gaps in a stream (steps much longer than its typical period).

Conventions: ``T_parent_child`` maps child coordinates into the parent frame,
``p_parent = T @ p_child`` (TF's convention and the package's sensor-to-world convention with
the base frame as the world). Times are float64 seconds.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.poses import invert_pose

_QUAT_NORM_TOL = 1e-3


# ---------------------------------------------------------------------------------------
# rotation helpers


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(x, y, z, w)`` -> rotation matrices ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3), dtype=np.float64)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` (x, y, z, w), w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape((*R.shape[:-2], 4))
    return np.where(q[..., 3:4] < 0, -q, q)


def normalize_quats(q: np.ndarray, source: str = "<quaternions>") -> np.ndarray:
    """Normalise quaternions ``(..., 4)``; raise :class:`RecordingError` on non-unit input.

    A norm off by more than 1e-3 (or zero / non-finite) means a corrupt message, not rounding.
    """
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = ~np.isfinite(n) | (np.abs(n - 1.0) > _QUAT_NORM_TOL)
    if np.any(bad):
        k = int(np.count_nonzero(bad))
        raise RecordingError(
            f"{source}: {k} rotation quaternion(s) are not unit length (e.g. norm "
            f"{float(n[bad][0]):.4g}); the recording's transforms are corrupt"
        )
    return q / n


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions along the shorter arc.

    ``q0, q1``: (N, 4) ``(x, y, z, w)``; ``s``: (N,) in [0, 1]. Returns (N, 4) unit quaternions.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # q and -q are the same rotation: take the short way
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-9  # nearly identical: linear interpolation is exact enough
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def make_transform(translation: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Translations (..., 3) and quaternions (..., 4) -> rigid transforms (..., 4, 4)."""
    t = np.asarray(translation, dtype=np.float64)
    R = quat_to_matrix(quat)
    T = np.zeros((*R.shape[:-2], 4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------------------
# interpolation


def interpolate_poses(
    times: np.ndarray,
    translations: np.ndarray,
    quats: np.ndarray,
    query: np.ndarray,
    *,
    max_gap: float | None = None,
    tolerance: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a sampled trajectory at ``query`` times.

    Args:
        times: (M,) strictly increasing sample times, seconds.
        translations: (M, 3); quats: (M, 4) unit ``(x, y, z, w)``.
        query: (N,) times to evaluate.
        max_gap: if set, a query between two samples further apart than this is invalid
            (interpolating across a dropout would invent motion).
        tolerance: a query this close outside the span snaps to the end sample.

    Returns:
        ``(T, valid)``: (N, 4, 4) float64 transforms (identity where invalid) and (N,) bool.
        Queries outside ``[times[0] - tol, times[-1] + tol]`` are invalid: never extrapolated.
    """
    times = np.asarray(times, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    quats = np.asarray(quats, dtype=np.float64)
    n = query.shape[0]
    out = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    if times.size == 0 or n == 0:
        return out, np.zeros(n, dtype=bool)
    valid = np.isfinite(query) & (query >= times[0] - tolerance) & (query <= times[-1] + tolerance)
    if times.size == 1:
        out[valid] = make_transform(translations[0], quats[0])
        return out, valid
    qc = np.clip(query, times[0], times[-1])
    hi = np.searchsorted(times, qc, side="right").clip(1, times.size - 1)
    lo = hi - 1
    dt = times[hi] - times[lo]
    s = ((qc - times[lo]) / dt).clip(0.0, 1.0)
    if max_gap is not None:
        # a query exactly on a sample is fine even if its neighbour is far away
        on_sample = (np.abs(qc - times[lo]) <= tolerance) | (np.abs(qc - times[hi]) <= tolerance)
        valid &= (dt <= max_gap) | on_sample
    t = translations[lo] + s[:, None] * (translations[hi] - translations[lo])
    q = slerp(quats[lo], quats[hi], s)
    T = make_transform(t, q)
    out[valid] = T[valid]
    return out, valid


@dataclass
class _Edge:
    parent: str
    child: str
    static: bool
    times: np.ndarray  # (M,) sorted unique
    translations: np.ndarray  # (M, 3)
    quats: np.ndarray  # (M, 4)


@dataclass
class TransformStats:
    """What :class:`TransformBuffer` did with its input (for the import report)."""

    messages: int = 0
    duplicates: int = 0
    """Samples of one edge with the same timestamp as an earlier one (the last one wins)."""
    out_of_order: int = 0
    """Samples that arrived with an older timestamp than the previous one of their edge."""
    reparented: list[str] = field(default_factory=list)
    """Frames published with more than one parent (the first parent is kept)."""


class TransformBuffer:
    """A TF tree: static and time-varying parent->child transforms, composed on demand.

    Feed samples with :meth:`add`, then call :meth:`finalize` (sorts each edge by time and
    drops duplicate stamps) before :meth:`lookup`.
    """

    def __init__(self, max_gap: float | None = 1.0, tolerance: float = 1e-6) -> None:
        self.max_gap = max_gap
        self.tolerance = tolerance
        self._raw: dict[str, dict] = {}
        self._edges: dict[str, _Edge] = {}
        self.stats = TransformStats()
        self._final = False

    @staticmethod
    def _clean(name: str) -> str:
        return name.lstrip("/")

    def add(
        self,
        parent: str,
        child: str,
        stamp: float,
        translation: Iterable[float],
        quat: Iterable[float],
        *,
        static: bool = False,
    ) -> None:
        """Add one transform sample ``T_parent_child`` at ``stamp`` seconds."""
        parent, child = self._clean(parent), self._clean(child)
        self.stats.messages += 1
        if not parent or not child or parent == child:
            raise RecordingError(f"TF: invalid transform {parent!r} -> {child!r}")
        raw = self._raw.get(child)
        if raw is None:
            raw = self._raw[child] = {"parent": parent, "static": static, "t": [], "x": [], "q": []}
        elif raw["parent"] != parent:
            if child not in self.stats.reparented:
                self.stats.reparented.append(child)
            return
        raw["static"] = raw["static"] or static
        if raw["t"] and stamp < raw["t"][-1]:
            self.stats.out_of_order += 1
        raw["t"].append(float(stamp))
        raw["x"].append(list(translation))
        raw["q"].append(list(quat))
        self._final = False

    def finalize(self) -> None:
        """Sort samples, drop duplicate stamps (keep the last), validate quaternions."""
        self._edges = {}
        for child, raw in self._raw.items():
            t = np.asarray(raw["t"], dtype=np.float64)
            x = np.asarray(raw["x"], dtype=np.float64).reshape(-1, 3)
            q = normalize_quats(
                np.asarray(raw["q"], dtype=np.float64).reshape(-1, 4),
                f"TF {raw['parent']} -> {child}",
            )
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
                raise RecordingError(
                    f"TF {raw['parent']} -> {child}: NaN or infinite values in transforms"
                )
            if raw["static"]:
                # a static transform holds at all times; a re-publication replaces it
                t, x, q = t[-1:], x[-1:], q[-1:]
            else:
                order = np.argsort(t, kind="stable")
                t, x, q = t[order], x[order], q[order]
                # keep the last sample of each run of equal stamps
                keep = np.ones(t.size, dtype=bool)
                keep[:-1] = t[1:] != t[:-1]
                self.stats.duplicates += int(t.size - keep.sum())
                t, x, q = t[keep], x[keep], q[keep]
            self._edges[child] = _Edge(raw["parent"], child, raw["static"], t, x, q)
        self._final = True

    @property
    def frames(self) -> set[str]:
        """Every frame named in the tree."""
        names = set(self._raw)
        names.update(r["parent"] for r in self._raw.values())
        return names

    def parent_of(self, frame: str) -> str | None:
        """The parent of ``frame``, or None for a root / unknown frame."""
        raw = self._raw.get(self._clean(frame))
        return raw["parent"] if raw else None

    def _chain(self, frame: str) -> list[str]:
        """``[frame, parent, grandparent, ..., root]``."""
        chain = [frame]
        seen = {frame}
        while (p := self.parent_of(chain[-1])) is not None:
            if p in seen:
                raise RecordingError(f"TF: the frames {sorted(seen)} form a cycle")
            chain.append(p)
            seen.add(p)
        return chain

    def root_of(self, frame: str) -> str:
        """The root frame of the tree holding ``frame``."""
        return self._chain(self._clean(frame))[-1]

    def time_span(self, frame: str, base: str) -> tuple[float, float] | None:
        """Times for which every time-varying edge between ``base`` and ``frame`` has samples."""
        edges = self._path_edges(self._clean(base), self._clean(frame))
        dyn = [e for e, _ in edges if not e.static]
        if not dyn:
            return (-np.inf, np.inf)
        return (max(e.times[0] for e in dyn), min(e.times[-1] for e in dyn))

    def _path_edges(self, base: str, frame: str) -> list[tuple[_Edge, bool]]:
        """Edges from base to frame; the bool says whether the edge is walked child->parent."""
        if not self._final:
            self.finalize()
        for name in (base, frame):
            if name not in self.frames:
                known = ", ".join(sorted(self.frames)) or "none"
                raise RecordingError(f"TF has no frame {name!r} (frames in the recording: {known})")
        up_base = self._chain(base)
        up_frame = self._chain(frame)
        common = next((f for f in up_frame if f in set(up_base)), None)
        if common is None:
            raise RecordingError(
                f"TF frames {base!r} and {frame!r} are not connected (roots "
                f"{up_base[-1]!r} and {up_frame[-1]!r}); publish the missing transform"
            )
        # base -> common: walk edges child->parent (inverted); common -> frame: parent->child
        path = [(self._edges[f], True) for f in up_base[: up_base.index(common)]]
        down = [self._edges[f] for f in up_frame[: up_frame.index(common)]]
        path += [(e, False) for e in reversed(down)]
        return path

    def lookup(self, base: str, frame: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T_base_frame`` at each time: (N, 4, 4) float64 and (N,) bool valid.

        A time is invalid when it lies outside the samples of any time-varying edge on the
        path (or inside a gap longer than ``max_gap``); those poses are identity, never guessed.
        """
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        n = times.size
        T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        valid = np.ones(n, dtype=bool)
        for edge, inverted in self._path_edges(self._clean(base), self._clean(frame)):
            if edge.static:
                E = np.broadcast_to(make_transform(edge.translations[0], edge.quats[0]), (n, 4, 4))
                ok = np.ones(n, dtype=bool)
            else:
                E, ok = interpolate_poses(
                    edge.times,
                    edge.translations,
                    edge.quats,
                    times,
                    max_gap=self.max_gap,
                    tolerance=self.tolerance,
                )
            # inverted edge: we go from child to parent, i.e. multiply by T_child_parent
            T = T @ (invert_pose(E) if inverted else E)
            valid &= ok
        T[~valid] = np.eye(4)
        return T, valid


# ---------------------------------------------------------------------------------------
# streams


class SyncConfig(BaseModel):
    """Clock offsets and tolerances for aligning sensor streams with the pose stream.

    A sensor's time on the pose clock is ``stamp + offset``. Defaults assume all streams are
    stamped by one clock (the usual ROS set-up with hardware-synchronised drivers).
    """

    model_config = ConfigDict(extra="forbid")

    sonar_offset: float = 0.0
    """Seconds added to every sonar timestamp before the pose lookup."""
    camera_offset: float = 0.0
    """Seconds added to every camera timestamp before the pose lookup."""
    max_tf_gap: float = Field(1.0, gt=0)
    """Longest gap (s) between two samples of a moving TF edge that may be interpolated across."""
    tolerance: float = Field(1e-6, ge=0)
    """A sensor time this close outside the TF span snaps to the end sample."""
    gap_factor: float = Field(3.0, gt=1)
    """A step longer than ``gap_factor`` times the median period is reported as a gap."""


@dataclass
class Gap:
    """A dropout in one stream: no samples strictly between ``start`` and ``end``."""

    stream: str
    start: float
    end: float

    @property
    def duration(self) -> float:
        return self.end - self.start


def find_gaps(times: np.ndarray, stream: str, factor: float = 3.0) -> list[Gap]:
    """Steps in sorted ``times`` (N,) longer than ``factor`` times the median step."""
    t = np.asarray(times, dtype=np.float64)
    if t.size < 3:
        return []
    d = np.diff(t)
    med = float(np.median(d))
    if med <= 0:
        return []
    idx = np.nonzero(d > factor * med)[0]
    return [Gap(stream, float(t[i]), float(t[i + 1])) for i in idx]


def monotonic_mask(times: np.ndarray) -> np.ndarray:
    """(N,) bool: keep a sample only if its time is finite and after every kept one before it."""
    t = np.asarray(times, dtype=np.float64)
    keep = np.zeros(t.size, dtype=bool)
    last = -np.inf
    for i, v in enumerate(t):  # sequential by nature: each decision depends on the last kept
        if np.isfinite(v) and v > last:
            keep[i] = True
            last = v
    return keep


def nearest_indices(
    times: np.ndarray, query: np.ndarray, max_dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """For each query time the index of the nearest sample in sorted ``times``.

    Returns ``(index (N,), valid (N,))``; a match further than ``max_dt`` is invalid. Used to
    pair samples of streams at different rates (e.g. a CameraInfo for every image).
    """
    t = np.asarray(times, dtype=np.float64)
    q = np.asarray(query, dtype=np.float64)
    if t.size == 0:
        return np.zeros(q.size, dtype=np.int64), np.zeros(q.size, dtype=bool)
    hi = np.searchsorted(t, q).clip(0, t.size - 1)
    lo = (hi - 1).clip(0, t.size - 1)
    pick = np.where(np.abs(t[lo] - q) <= np.abs(t[hi] - q), lo, hi)
    return pick, np.abs(t[pick] - q) <= max_dt


def read_tum(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM trajectory file: lines ``t tx ty tz qx qy qz qw`` (``#`` comments).

    Returns ``(times (M,), translations (M, 3), quats (M, 4))`` sorted by time, duplicates
    removed (the last wins). Raises :class:`RecordingError` naming the file and line.
    """
    from pathlib import Path

    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{p}: cannot read the trajectory ({exc})") from None
    rows = []
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise RecordingError(f"{p}:{i}: expected 8 numbers (t tx ty tz qx qy qz qw)")
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise RecordingError(f"{p}:{i}: not a number in {s!r}") from None
        if not all(np.isfinite(vals)):
            raise RecordingError(f"{p}:{i}: NaN or infinite value")
        rows.append(vals)
    if not rows:
        raise RecordingError(f"{p}: the trajectory has no poses")
    a = np.asarray(rows, dtype=np.float64)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    keep = np.ones(len(a), dtype=bool)
    keep[:-1] = a[1:, 0] != a[:-1, 0]
    a = a[keep]
    return a[:, 0], a[:, 1:4], normalize_quats(a[:, 4:8], str(p))
