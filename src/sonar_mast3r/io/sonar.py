"""Imaging-sonar geometry and frames.

Sonar frame convention (``docs/decisions.md``): +x along the boresight (azimuth 0),
+y across the fan (azimuth = atan2(y, x)), +z across the elevation aperture
(elevation = atan2(z, hypot(x, y))). Poses are sonar-to-world ``T_WS``.

Image layouts:

* ``polar``: (n_ranges, n_beams); row 0 is the nearest range bin, column b is beam b in
  increasing azimuth order.
* ``cartesian``: the Oculus fan image, (n_ranges, cartesian_width); row 0 is the far edge
  (max range), the sonar head sits just below the last row at the centre column, columns grow
  with +y (azimuth) unless ``cartesian_mirrored`` (as written by the Oculus driver: the image
  must be flipped left-right to put +y on the right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sonar_mast3r.errors import DatasetError

SonarLayout = Literal["polar", "cartesian"]


@dataclass(frozen=True, eq=False)
class SonarGeometry:
    """Geometry of a multibeam imaging sonar (defaults: Oculus M3000d in its 1.2 MHz mode)."""

    min_range: float = 0.1
    """Nearest usable range in metres (closer returns are near-field ringing)."""
    max_range: float = 2.0
    """Operator-set maximum range in metres."""
    n_beams: int = 512
    n_ranges: int = 398
    """Range bins (polar rows, or cartesian image height)."""
    azimuth_fov: float = math.radians(130.0)
    """Horizontal (azimuth) field of view in radians."""
    elevation_aperture: float = math.radians(20.0)
    """Vertical (elevation) aperture in radians."""
    layout: SonarLayout = "polar"
    """How this sensor's frames store their images."""
    cartesian_width: int | None = None
    """Width of the cartesian fan image; ``None`` derives it (see :meth:`cartesian_shape`)."""
    cartesian_mirrored: bool = False
    """True when cartesian images are stored left-right mirrored (Oculus driver)."""
    frequency_hz: float | None = 1.2e6
    """Carrier frequency in Hz; ``None`` when a recording does not say."""
    model: str = "Oculus M3000d"
    beam_angles_table: np.ndarray | None = field(default=None, repr=False)
    """Optional explicit beam azimuths (n_beams,) in radians, increasing."""
    ranges_table: np.ndarray | None = field(default=None, repr=False)
    """Optional explicit range of each bin (n_ranges,) in metres, increasing."""

    def __post_init__(self) -> None:
        def bad(problem: str) -> DatasetError:
            return DatasetError("<sonar geometry>", problem)

        for key in ("n_beams", "n_ranges", "cartesian_width"):
            v = getattr(self, key)
            if v is None and key == "cartesian_width":
                continue
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
                raise bad(f"{key} must be a positive integer, got {v!r}")
        lo, hi = float(self.min_range), float(self.max_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise bad(f"need 0 <= min_range < max_range (metres), got {lo!r} and {hi!r}")
        fov, el = float(self.azimuth_fov), float(self.elevation_aperture)
        if not 0 < fov <= 2 * math.pi:
            raise bad(f"azimuth_fov must be in (0, 2 pi] radians, got {fov!r} (degrees?)")
        if not 0 < el < math.pi:
            raise bad(f"elevation_aperture must be in (0, pi) radians, got {el!r} (degrees?)")
        if self.layout not in ("polar", "cartesian"):
            raise bad(f"layout must be 'polar' or 'cartesian', got {self.layout!r}")
        for key, n in (("beam_angles_table", self.n_beams), ("ranges_table", self.n_ranges)):
            table = getattr(self, key)
            if table is None:
                continue
            a = np.asarray(table, dtype=np.float64)
            if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
                raise bad(f"{key} must hold {n} finite, strictly increasing values")

    @property
    def range_resolution(self) -> float:
        """Metres per range bin (= per cartesian pixel): ``max_range / n_ranges``."""
        return self.max_range / self.n_ranges

    def beam_angles(self) -> np.ndarray:
        """Azimuth of each beam centre, (n_beams,) radians: ``(b + 0.5) * fov / n - fov / 2``."""
        if self.beam_angles_table is not None:
            return np.asarray(self.beam_angles_table, dtype=np.float64)
        b = np.arange(self.n_beams, dtype=np.float64)
        return (b + 0.5) * self.azimuth_fov / self.n_beams - self.azimuth_fov / 2

    def ranges(self) -> np.ndarray:
        """Range of each bin centre, (n_ranges,) metres: ``(p + 0.5) * range_resolution``."""
        if self.ranges_table is not None:
            return np.asarray(self.ranges_table, dtype=np.float64)
        return (np.arange(self.n_ranges, dtype=np.float64) + 0.5) * self.range_resolution

    def cartesian_shape(self) -> tuple[int, int]:
        """(height, width) of the cartesian fan image.

        Width defaults to ``round(2 * max_range * sin(fov / 2) / range_resolution) + 1``
        (722 for the M3000d at 2 m with 398 bins).
        """
        if self.cartesian_width is not None:
            return self.n_ranges, self.cartesian_width
        half = self.max_range * math.sin(self.azimuth_fov / 2) / self.range_resolution
        return self.n_ranges, round(2 * half) + 1

    def image_shape(self) -> tuple[int, int]:
        """Shape of a frame image in this geometry's ``layout``."""
        if self.layout == "polar":
            return self.n_ranges, self.n_beams
        return self.cartesian_shape()


@dataclass(eq=False)
class SonarFrame:
    """One sonar ping: an intensity image with its time and sonar-to-world pose."""

    image: np.ndarray
    """uint8 or float32 intensities in the geometry's layout (see module docstring)."""
    timestamp: float
    """Seconds (any fixed epoch; monotonic within a pass)."""
    pose: np.ndarray
    """``T_WS`` float64 (4, 4), sonar-to-world."""
    index: int = 0
