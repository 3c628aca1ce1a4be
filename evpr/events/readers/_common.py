"""Pieces shared by the readers: the source record, geometry resolution, column conversion."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.types import EVENT_DTYPE, Sensor, validate_events

log = logging.getLogger(__name__)


#: events per chunk when a reader slices a large array (about 16 MB of canonical events)
CHUNK_EVENTS = 1 << 20


class CorruptEventsError(EventFormatError, EventValidationError):
    """Events decoded from a binary word stream (EVT 2.0 / 3.0) break the canonical rules.

    Garbage or a wrong ``--sensor``: both an :class:`EventFormatError` and an
    :class:`EventValidationError`.
    """


#: formats whose events are decoded from raw words: invalid events there mean corrupt data
DECODED_FORMATS = ("evt2", "evt3", "rosbag1-evt2", "rosbag1-evt3", "aedat2", "aedat31")


@dataclass
class Source:
    """An opened event file: its format, geometry and an iterator over event chunks.

    Attributes:
        format: format name (``"evt3"``, ``"aedat4"``, ...), as printed by ``evpr events info``.
        width, height: sensor geometry in pixels.
        chunks: canonical (not yet validated) event arrays in file order.
        extra: format-specific facts gathered while reading (e.g. ``"triggers"``), filled as
            ``chunks`` is consumed.
    """

    format: str
    width: int
    height: int
    chunks: Iterator[np.ndarray]
    extra: dict = field(default_factory=dict)


def resolve_geometry(
    path: Path,
    fmt: str,
    from_file: Sensor | None,
    sensor: Sensor | None,
    sample: Callable[[], np.ndarray] | None = None,
) -> Sensor:
    """The file's own geometry if it has one, else ``sensor``, else the geometry of the events'
    bounds (``sample()``: some of the file's events, rounded up to a standard sensor by
    :func:`evpr.events.readers.sensors.geometry_from_bounds`, with a warning), else an error
    saying what to pass."""
    if from_file is not None:
        if sensor is not None and tuple(sensor) != tuple(from_file):
            log.warning(
                "%s: the file says its sensor is %dx%d; ignoring the given %dx%d",
                path,
                *from_file,
                *sensor,
            )
        return int(from_file[0]), int(from_file[1])
    if sensor is not None:
        return sensor
    if sample is not None:
        from evpr.events.readers.sensors import STANDARD_ANY, geometry_from_bounds

        w, h = geometry_from_bounds(sample(), STANDARD_ANY)
        log.warning(
            "%s: the %s file does not say its sensor geometry; %dx%d inferred from the events' "
            "bounds (pass --sensor WxH if that is wrong)",
            path,
            fmt,
            w,
            h,
        )
        return w, h
    raise EventFormatError(
        f"{path}: the {fmt} file does not say its sensor geometry; pass --sensor WxH "
        "(sensor=(width, height) in Python), e.g. --sensor 640x480"
    )


def to_microseconds(t: np.ndarray, path: Path | str) -> np.ndarray:
    """Timestamps to int64 µs: integers are taken as µs, floats as seconds (rounded to µs)."""
    t = np.asarray(t)
    if t.dtype.kind == "f":
        if t.size and not np.all(np.isfinite(t)):
            raise EventFormatError(f"{path}: timestamps contain NaN or infinity")
        return np.rint(t * 1e6).astype(np.int64)
    if t.dtype.kind == "u" and t.size and int(t.max()) > np.iinfo(np.int64).max:
        raise EventFormatError(f"{path}: timestamp {int(t.max())} does not fit in int64 µs")
    if t.dtype.kind not in "iub":
        raise EventFormatError(f"{path}: timestamps have the unsupported type {t.dtype}")
    return t.astype(np.int64, copy=False)


ALIASES = {
    "x": ("x",),
    "y": ("y",),
    "t": ("t", "ts", "timestamp", "timestamps", "time"),
    "p": ("p", "polarity", "pol", "on"),
}


def pick_columns(names: list[str] | tuple[str, ...], path: Path | str) -> dict[str, str] | None:
    """Map canonical x, y, t, p to the names present (aliases allowed); None if incomplete."""
    lower = {n.lower(): n for n in names}
    out = {}
    for key, aliases in ALIASES.items():
        hit = next((lower[a] for a in aliases if a in lower), None)
        if hit is None:
            return None
        out[key] = hit
    return out


def columns_to_events(cols: Mapping[str, np.ndarray], path: Path | str) -> np.ndarray:
    """Canonical events from x, y, t, p columns, checking what packing into uint16 would hide."""
    n = len(cols["t"])
    for k in ("x", "y", "p"):
        if len(cols[k]) != n:
            raise EventFormatError(
                f"{path}: event columns differ in length: t has {n}, {k} has {len(cols[k])}"
            )
    out = np.empty(n, dtype=EVENT_DTYPE)
    for k in ("x", "y"):
        c = np.asarray(cols[k])
        if c.dtype.kind not in "iub":
            if c.dtype.kind == "f" and c.size and np.any(c != np.floor(c)):
                raise EventFormatError(f"{path}: {k} coordinates are not integers")
            if c.dtype.kind not in "iubf":
                raise EventFormatError(f"{path}: {k} has the unsupported type {c.dtype}")
        if c.size and (c.min() < 0 or c.max() > 65535):
            raise EventValidationError(
                f"{path}: {k} coordinate {c.min() if c.min() < 0 else c.max()} is out of range"
            )
        out[k] = c
    out["t"] = to_microseconds(cols["t"], path)
    out["p"] = np.asarray(cols["p"]) > 0
    return out


def check_chunks(src: Source, path: Path | str) -> Iterator[np.ndarray]:
    """Validate each chunk of ``src`` for its geometry and the time order across chunks.

    Errors (:class:`EventValidationError`) name ``path`` and the index of the first bad event.
    """
    last_t: int | None = None
    offset = 0
    for chunk in src.chunks:
        if chunk.size == 0:
            continue
        try:
            chunk = validate_events(chunk, src.width, src.height)
        except EventValidationError as exc:
            where = f" (in the chunk starting at event {offset})" if offset else ""
            if src.format in DECODED_FORMATS:
                raise CorruptEventsError(
                    f"{path}: corrupt {src.format} data or wrong sensor geometry: {exc}{where}"
                ) from None
            raise EventValidationError(f"{path}: {exc}{where}") from None
        first = int(chunk["t"][0])
        if last_t is not None and first < last_t:
            raise (CorruptEventsError if src.format in DECODED_FORMATS else EventValidationError)(
                f"{path}: timestamps decrease at event {offset} ({last_t} -> {first} us)"
            )
        last_t = int(chunk["t"][-1])
        offset += chunk.size
        yield chunk


def concat(chunks: list[np.ndarray]) -> np.ndarray:
    if not chunks:
        return np.empty(0, dtype=EVENT_DTYPE)
    if len(chunks) == 1:
        return np.ascontiguousarray(chunks[0])
    return np.concatenate(chunks)


def joined(parts: Iterator[np.ndarray], n: int = CHUNK_EVENTS) -> Iterator[np.ndarray]:
    """Consecutive event arrays (a format's packets) joined into chunks of at least ``n``
    events (the last one smaller), so that tiny packets do not make tiny chunks."""
    pending, count = [], 0
    for ev in parts:
        pending.append(ev)
        count += ev.size
        if count >= n:
            yield np.concatenate(pending)
            pending, count = [], 0
    if pending:
        yield np.concatenate(pending)


def slices(arr, n: int = CHUNK_EVENTS) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` ranges covering ``range(n_total)`` in steps of ``n``."""
    total = len(arr) if not isinstance(arr, int) else arr
    for start in range(0, total, n):
        yield start, min(start + n, total)


class TimeUnwrapper:
    """Unwraps a ``bits``-bit timestamp counter across chunks: a drop of more than half the
    range between consecutive stamps counts as one wrap (DAT, AEDAT 2.0 files).

    ``unwrap(t)`` takes the raw stamps of the next chunk (any unsigned integers) and returns
    int64 times with the wraps so far added (``t + wraps * 2**bits``).
    """

    def __init__(self, bits: int = 32) -> None:
        self.bits = int(bits)
        self.wraps = 0
        self.last: int | None = None

    def unwrap(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t).astype(np.int64)
        if t.size == 0:
            return t
        first = self.last if self.last is not None else int(t[0])
        prev = np.concatenate(([first], t[:-1]))
        wraps = self.wraps + np.cumsum(t < prev - (1 << (self.bits - 1)))
        self.last, self.wraps = int(t[-1]), int(wraps[-1])
        return t + (wraps << self.bits)
