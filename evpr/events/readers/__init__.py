"""Readers for event-camera recordings: one module a format, picked by content and extension.

Every reader gives canonical events (:data:`evpr.events.types.EVENT_DTYPE`, t in µs, p 1 = ON)
validated for the sensor geometry, which comes from the file when it carries it, else from
``sensor=(width, height)`` (``--sensor WxH``), else is an error. See ``docs/event-formats.md``.

Public API:

- :func:`read_events` ``(path, sensor=None) -> (EventStream, format_name)``
- :func:`iter_windows` ``(path, window_us, sensor=None) -> Iterator[EventStream]`` and
  :func:`iter_window_bounds` (the same with each window's ``(t_start, t_end)``)
- :func:`open_events` -> :class:`Source` (format, geometry, lazy chunk iterator)
- :func:`decode_evt3`, :func:`decode_evt2`, :func:`decode_evt21` (byte chunks, for the service),
  :func:`encode_evt3`, :func:`encode_evt2`, :func:`parse_raw_header`
- :func:`iter_dvs_event_arrays` (ROS1 ``dvs_msgs/EventArray`` messages, for importers)
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.readers._common import (
    Sensor,
    Source,
    check_chunks,
    concat,
)
from evpr.events.readers.evt2 import encode_evt2
from evpr.events.readers.evt3 import encode_evt3
from evpr.events.readers.prophesee_raw import decode_evt2, decode_evt3, decode_evt21
from evpr.events.readers.raw_header import parse_raw_header
from evpr.events.readers.rosbag1 import iter_dvs_event_arrays
from evpr.events.readers.text import looks_like_text
from evpr.events.readers.windows import last_window, sliding_windows, window_bounds, window_of
from evpr.events.types import EventStream, parse_sensor, validate_events

log = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "Source",
    "decode_evt2",
    "decode_evt21",
    "decode_evt3",
    "detect_format",
    "encode_evt2",
    "encode_evt3",
    "iter_dvs_event_arrays",
    "iter_window_bounds",
    "iter_windows",
    "open_events",
    "parse_raw_header",
    "parse_sensor",
    "read_events",
    "read_last_window",
    "read_window",
    "iter_sliding_windows",
]

#: file kinds; a RAW file's format name is its encoding (evt2 / evt3), a bag's is rosbag1-*
FORMATS = (
    "npy",
    "npz",
    "text",
    "raw",
    "dat",
    "aedat2",
    "aedat31",
    "aedat4",
    "rosbag1",
    "rosbag2",
    "hdf5",
    "parquet",
)

_MAGIC = (
    (b"\x93NUMPY", "npy"),
    (b"PK\x03\x04", "npz"),
    (b"\x89HDF\r\n\x1a\n", "hdf5"),
    (b"PAR1", "parquet"),
    (b"#!AER-DAT4", "aedat4"),
    (b"#!AER-DAT2.0", "aedat2"),
    (b"#!AER-DAT3.1", "aedat31"),
    (b"#ROSBAG V2.0", "rosbag1"),
)
_EXTENSIONS = {
    ".npy": "npy",
    ".npz": "npz",
    ".txt": "text",
    ".raw": "raw",
    ".dat": "dat",
    ".aedat4": "aedat4",
    ".bag": "rosbag1",
    ".h5": "hdf5",
    ".hdf5": "hdf5",
    ".parquet": "parquet",
}


def detect_format(path: str | Path) -> str:
    """The file kind (one of :data:`FORMATS`) from its first bytes, the extension breaking ties.

    Raises:
        EventFormatError: missing, empty or unrecognised file.
    """
    from evpr.events.readers.rosbag2 import bag_directory

    path = Path(path)
    if not path.exists():
        raise EventFormatError(f"{path}: no such file")
    if bag_directory(path) is not None:
        return "rosbag2"
    if path.is_dir():
        raise EventFormatError(f"{path}: is a directory, not an event file (nor a ROS2 bag)")
    with path.open("rb") as f:
        head = f.read(4096)
    if not head:
        raise EventFormatError(f"{path}: empty file")
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    if head.startswith(b"#!AER-DAT"):
        raise EventFormatError(
            f"{path}: AEDAT 2.0, 3.1 and 4.0 are supported, not {head[:12]!r} (DV converts "
            "older AEDAT files to 4.0)"
        )
    if head.startswith(b"%"):
        from evpr.events.readers.dat import looks_like_dat

        header, _ = parse_raw_header(head)
        if header.get("version") in ("evt2", "evt21", "evt3") or path.suffix.lower() == ".raw":
            return "raw"
        if looks_like_dat(header, path):
            return "dat"
    if looks_like_text(head):
        return "text"
    ext = _EXTENSIONS.get(path.suffix.lower())
    what = f"its extension says {ext} but its content does not match" if ext else "unknown format"
    raise EventFormatError(
        f"{path}: not a recognised event file ({what}; supported: .npy, .npz, text 't x y p', "
        "Prophesee RAW EVT2/EVT2.1/EVT3, Prophesee DAT, AEDAT 2.0/3.1/4.0, ROS1 .bag, ROS2 bag "
        "directory, HDF5, parquet)"
    )


def open_events(
    path: str | Path, sensor: str | Sensor | None = None, *, topic: str | None = None
) -> Source:
    """Open an event file: its format name, geometry and a lazy iterator over event chunks.

    ``topic`` picks the event topic of a bag holding several. Chunks are not yet validated;
    pass the source to :func:`iter_chunks` for validated ones.
    """
    path = Path(path)
    sensor = parse_sensor(sensor)
    kind = detect_format(path)
    if kind == "npy":
        from evpr.events.readers.numpy_files import open_npy as opener
    elif kind == "npz":
        from evpr.events.readers.numpy_files import open_npz as opener
    elif kind == "text":
        from evpr.events.readers.text import open_text as opener
    elif kind == "raw":
        from evpr.events.readers.prophesee_raw import open_raw as opener
    elif kind == "dat":
        from evpr.events.readers.dat import open_dat as opener
    elif kind == "aedat4":
        from evpr.events.readers.aedat4 import open_aedat4 as opener
    elif kind == "aedat2":
        from evpr.events.readers.aedat2 import open_aedat2 as opener
    elif kind == "aedat31":
        from evpr.events.readers.aedat31 import open_aedat31 as opener
    elif kind == "hdf5":
        from evpr.events.readers.hdf5 import open_hdf5 as opener
    elif kind == "parquet":
        from evpr.events.readers.parquet import open_parquet as opener
    elif kind == "rosbag2":
        from evpr.events.readers.rosbag2 import open_bag2

        return open_bag2(path, sensor, topic)
    else:
        from evpr.events.readers.rosbag1 import open_bag

        return open_bag(path, sensor, topic)
    return opener(path, sensor)


def iter_chunks(
    path: str | Path, sensor: str | Sensor | None = None, *, topic: str | None = None
) -> tuple[Source, Iterator[np.ndarray]]:
    """``(source, validated chunks)``: bounded-memory access to a whole recording."""
    src = open_events(path, sensor, topic=topic)
    return src, check_chunks(src, Path(path))


def read_events(
    path: str | Path,
    sensor: str | Sensor | None = None,
    *,
    sort: bool = False,
    topic: str | None = None,
) -> tuple[EventStream, str]:
    """Read a whole recording.

    Args:
        path: the event file (format detected from its content, see :data:`FORMATS`).
        sensor: ``(width, height)`` or ``"WxH"``, used when the file has no geometry.
        sort: sort events by time instead of raising on timestamps that go back.
        topic: event topic of a ROS bag with several.

    Returns:
        ``(EventStream, format_name)``; format names: ``npy``, ``npz``, ``text``, ``evt2``,
        ``evt21``, ``evt3``, ``dat``, ``aedat2``, ``aedat31``, ``aedat4``, ``rosbag1-dvs``,
        ``rosbag1-evt3``, ``rosbag1-evt2``, ``rosbag1-evt21``, ``rosbag1-mono``,
        ``rosbag2-dvs``, ``rosbag2-evt3``, ``rosbag2-evt2``, ``rosbag2-evt21``,
        ``rosbag2-mono``, ``hdf5``, ``parquet``.

    Raises:
        EventFormatError: missing, empty, truncated, garbage file; geometry unknown.
        EventValidationError: events outside the sensor, or unsorted (without ``sort``).
    """
    path = Path(path)
    src = open_events(path, sensor, topic=topic)
    if sort:
        try:
            events = validate_events(concat(list(src.chunks)), src.width, src.height, sort=True)
        except EventValidationError as exc:
            raise EventValidationError(f"{path}: {exc}") from None
    else:
        events = concat(list(check_chunks(src, path)))
    if src.extra.get("dropped_untimed"):
        log.info(
            "%s: %d events before the first time word dropped", path, src.extra["dropped_untimed"]
        )
    return EventStream(events, src.width, src.height), src.format


def iter_window_bounds(
    path: str | Path,
    window_us: int,
    sensor: str | Sensor | None = None,
    *,
    t_start_us: int | None = None,
    topic: str | None = None,
) -> Iterator[tuple[int, int, EventStream]]:
    """Stream ``(t_start, t_end, EventStream)`` windows ``t_start <= t < t_end`` of a file.

    Windows are consecutive, ``window_us`` long, starting at ``t_start_us`` (default: the
    first event); empty windows are yielded too. Only one chunk (RAW: 8 MiB, arrays: 1 Mi
    events, bags/AEDAT: one message/packet) is in memory at a time, except for npz (loaded
    whole).
    """
    src, chunks = iter_chunks(path, sensor, topic=topic)
    for t0, t1, ev in window_bounds(chunks, window_us, t_start_us):
        yield t0, t1, EventStream(ev, src.width, src.height)


def iter_windows(
    path: str | Path, window_us: int, sensor: str | Sensor | None = None, **kwargs
) -> Iterator[EventStream]:
    """Stream consecutive fixed windows of ``window_us`` µs (see :func:`iter_window_bounds`).

    Window k holds the events with ``t_first + k * window_us <= t < t_first + (k+1) * window_us``.
    """
    for _t0, _t1, stream in iter_window_bounds(path, window_us, sensor, **kwargs):
        yield stream


def read_window(
    path: str | Path,
    t_start_us: int,
    t_end_us: int,
    sensor: str | Sensor | None = None,
    *,
    topic: str | None = None,
) -> EventStream:
    """The events with ``t_start_us < t <= t_end_us`` of a recording, streamed: memory holds
    one chunk plus the window whatever the file's size, and reading stops after ``t_end_us``
    (``benchmarks/bench_windows.py``)."""
    src, chunks = iter_chunks(path, sensor, topic=topic)
    return EventStream(window_of(chunks, int(t_start_us), int(t_end_us)), src.width, src.height)


def read_last_window(
    path: str | Path,
    window_us: int,
    sensor: str | Sensor | None = None,
    *,
    topic: str | None = None,
) -> tuple[EventStream, int | None]:
    """``(events within window_us of the last one, t_last)``, streamed with a rolling buffer:
    memory holds one chunk plus the window (the whole file is read)."""
    src, chunks = iter_chunks(path, sensor, topic=topic)
    ev, t_last = last_window(chunks, int(window_us))
    return EventStream(ev, src.width, src.height), t_last


def iter_sliding_windows(
    path: str | Path,
    every_us: int,
    window_us: int,
    sensor: str | Sensor | None = None,
    *,
    topic: str | None = None,
) -> Iterator[tuple[int, EventStream]]:
    """``(t_end, EventStream)`` of the windows ``t_end - window_us < t <= t_end`` every
    ``every_us`` (the first ends ``window_us`` after the first event), streamed."""
    src, chunks = iter_chunks(path, sensor, topic=topic)
    for t_end, ev in sliding_windows(chunks, every_us, window_us):
        yield t_end, EventStream(ev, src.width, src.height)
