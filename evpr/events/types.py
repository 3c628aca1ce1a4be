"""The canonical event array and its sensor geometry.

Events are a numpy structured array of dtype :data:`EVENT_DTYPE`: ``x`` and ``y`` pixel
coordinates (uint16, 0 <= x < width, 0 <= y < height), ``t`` timestamps in microseconds
(int64, non-decreasing) and ``p`` polarity (uint8, 1 = ON, 0 = OFF). An array never travels
without its sensor geometry: :class:`EventStream` holds both.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from evpr.core.errors import EventFormatError, EventValidationError

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "u1")])

#: A sensor's (or a grid's) ``(width, height)`` in pixels.
Sensor = tuple[int, int]

#: The largest width or height: event coordinates are uint16.
MAX_SENSOR_SIDE = 65535

# W and H as int() reads them (optional "+", digits, single "_" between digits), the
# separator x, X, the multiplication sign or a comma, white space around each.
_SIZE = re.compile(r"\s*(\+?\d+(?:_\d+)*)\s*[xX\u00d7,]\s*(\+?\d+(?:_\d+)*)\s*")


@dataclass(frozen=True)
class EventStream:
    """Canonical events plus the sensor size in pixels.

    Attributes:
        events: structured array of :data:`EVENT_DTYPE`, shape (N,), sorted by ``t``.
        width: sensor width in pixels.
        height: sensor height in pixels.
    """

    events: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return int(self.events.shape[0])

    @property
    def t_first_us(self) -> int | None:
        return int(self.events["t"][0]) if len(self) else None

    @property
    def t_last_us(self) -> int | None:
        return int(self.events["t"][-1]) if len(self) else None

    def window(self, t_start_us: int, t_end_us: int) -> EventStream:
        """Events with ``t_start_us < t <= t_end_us`` (binary search; no copy)."""
        t = self.events["t"]
        lo = int(np.searchsorted(t, t_start_us, side="right"))
        hi = int(np.searchsorted(t, t_end_us, side="right"))
        return EventStream(self.events[lo:hi], self.width, self.height)


def parse_sensor(
    sensor: str | Iterable[int] | None, what: str = "sensor geometry"
) -> Sensor | None:
    """A sensor or grid size, ``"WxH"`` or ``(W, H)``, as ``(W, H)``; None stays None.

    The text is two integers with ``x``, ``X``, ``×`` or ``,`` between them, white space
    allowed around each (``"346x260"``, ``" 346 X 260 "``, ``"346,260"``, ``"+346x2_60"``); a
    pair is two values ``int()`` takes. Each side must be 1 to :data:`MAX_SENSOR_SIDE`.

    Args:
        sensor: the size, or None.
        what: what the size is, for the error (``"sensor geometry"``, ``"grid"``).

    Raises:
        EventFormatError: ``invalid <what> <value>: expected WIDTHxHEIGHT ...``.
    """
    if sensor is None:
        return None
    size = _size_from_text(sensor) if isinstance(sensor, str) else _size_from_pair(sensor)
    if size is None or not all(1 <= v <= MAX_SENSOR_SIDE for v in size):
        raise EventFormatError(
            f"invalid {what} {sensor!r}: expected WIDTHxHEIGHT, each 1 to {MAX_SENSOR_SIDE} "
            "pixels, e.g. 346x260"
        )
    return size


def _size_from_text(text: str) -> Sensor | None:
    m = _SIZE.fullmatch(text)
    return (int(m.group(1)), int(m.group(2))) if m else None


def _size_from_pair(pair: Iterable[int]) -> Sensor | None:
    try:
        w, h = (int(v) for v in pair)
    except (TypeError, ValueError):
        return None
    return w, h


def make_events(x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Pack column arrays into a canonical structured array (no validation).

    ``p`` may be booleans, {0, 1} or {-1, 1}; anything > 0 is ON.
    """
    n = len(t)
    if not (len(x) == len(y) == len(p) == n):
        raise EventValidationError(
            f"event columns differ in length: x={len(x)} y={len(y)} t={n} p={len(p)}"
        )
    out = np.empty(n, dtype=EVENT_DTYPE)
    out["x"] = x
    out["y"] = y
    out["t"] = t
    out["p"] = np.asarray(p) > 0
    return out


def from_columns(columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """Canonical array from a mapping with keys x, y, t, p (e.g. an npz or HDF5 group)."""
    missing = [k for k in ("x", "y", "t", "p") if k not in columns]
    if missing:
        raise EventValidationError(f"event columns missing: {', '.join(missing)}")
    return make_events(columns["x"], columns["y"], columns["t"], columns["p"])


def validate_events(
    events: np.ndarray, width: int, height: int, *, sort: bool = False
) -> np.ndarray:
    """Check that ``events`` is canonical for a ``width`` x ``height`` sensor.

    Args:
        events: structured array with fields x, y, t, p (converted to :data:`EVENT_DTYPE`).
        width, height: sensor geometry in pixels.
        sort: if True, unsorted timestamps are sorted (stable); otherwise they are an error.

    Returns:
        The validated (possibly converted or sorted) array.

    Raises:
        EventValidationError: naming the first offending event.
    """
    if width <= 0 or height <= 0:
        raise EventValidationError(f"invalid sensor geometry {width}x{height}")
    if events.dtype.names is None or not {"x", "y", "t", "p"} <= set(events.dtype.names):
        raise EventValidationError(f"events need fields x, y, t, p; got dtype {events.dtype}")
    if events.dtype != EVENT_DTYPE:
        for name, lo in (("x", 0), ("y", 0)):
            col = events[name]
            if col.size and (col.min() < lo):
                raise EventValidationError(f"negative {name} coordinate {col.min()}")
        events = from_columns({k: events[k] for k in ("x", "y", "t", "p")})
    if events.size == 0:
        return events
    bad = np.flatnonzero((events["x"] >= width) | (events["y"] >= height))
    if bad.size:
        i = int(bad[0])
        raise EventValidationError(
            f"{bad.size} events outside the {width}x{height} sensor, first at index {i}: "
            f"x={int(events['x'][i])} y={int(events['y'][i])}"
        )
    t = events["t"]
    dec = np.flatnonzero(np.diff(t) < 0)
    if dec.size:
        if not sort:
            i = int(dec[0]) + 1
            raise EventValidationError(
                f"timestamps decrease at index {i} ({int(t[i - 1])} -> {int(t[i])} us); "
                "pass sort=True to sort them"
            )
        events = events[np.argsort(t, kind="stable")]
    return events
