"""Prophesee DAT files (TD / CD events), versions 1 and 2.

Layout: ASCII header lines ``% key value`` (``% Version 2``, ``% Width 640``, ``% Height
480``, ``% Date ...``; faery adds ``% T0 <µs>``), then two bytes: the event type (0x0C: CD
events; 0x00: TD events of older files) and the event size (8), then little-endian records of
that size: ``uint32 t`` (µs, wrapping at 2**32), ``uint32 data``:

=======  =================  =================  ===================
version  x                  y                  polarity
=======  =================  =================  ===================
1        bits 0..8          bits 9..16         bit 17
2        bits 0..13         bits 14..27        bits 28..31 (> 0: ON)
=======  =================  =================  ===================

Geometry: the header's ``Width`` / ``Height``, else ``--sensor``, else the events' bounds
(with a warning). Read in chunks of 1 Mi events; time wraps are counted across chunks.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import Sensor, Source, TimeUnwrapper, resolve_geometry
from evpr.events.readers.raw_header import header_geometry, parse_raw_header
from evpr.events.types import EVENT_DTYPE

CHUNK_EVENTS = 1 << 20
_HEADER_PROBE = 1 << 16
_EVENT_TYPES = (0x00, 0x0C)
_LAYOUT = {1: ((0, 0x1FF), (9, 0xFF), (17, 0x1)), 2: ((0, 0x3FFF), (14, 0x3FFF), (28, 0xF))}


def looks_like_dat(header: dict, path: Path) -> bool:
    """A ``%`` header with ``Version 1`` / ``Version 2`` and no EVT encoding line, or .dat."""
    return str(header.get("version", "")) in ("1", "2") or path.suffix.lower() == ".dat"


def _records(raw: np.ndarray, version: int) -> np.ndarray:
    (xs, xm), (ys, ym), (ps, pm) = _LAYOUT[version]
    data = raw["data"]
    out = np.empty(raw.size, dtype=EVENT_DTYPE)
    out["x"] = (data >> xs) & xm
    out["y"] = (data >> ys) & ym
    out["p"] = ((data >> ps) & pm) > 0
    return out


def open_dat(path: Path, sensor: Sensor | None = None) -> Source:
    """Open a DAT file: parse its header, resolve geometry, stream its events."""
    with path.open("rb") as f:
        head = f.read(_HEADER_PROBE)
    header, offset = parse_raw_header(head)
    version = {"1": 1, "2": 2}.get(str(header.get("version", "")).strip())
    if version is None:
        raise EventFormatError(
            f"{path}: not a Prophesee DAT file of version 1 or 2 (header Version "
            f"{header.get('version')!r})"
        )
    if len(head) < offset + 2:
        raise EventFormatError(f"{path}: the DAT header is not followed by the event type and size")
    etype, esize = head[offset], head[offset + 1]
    if etype not in _EVENT_TYPES or esize != 8:
        raise EventFormatError(
            f"{path}: DAT event type 0x{etype:02x} of size {esize} is not CD/TD events of 8 bytes"
        )
    start = offset + 2
    size = path.stat().st_size - start
    if size % 8:
        raise EventFormatError(
            f"{path}: truncated DAT file: {size} bytes of events is not a multiple of 8"
        )
    dtype = np.dtype([("t", "<u4"), ("data", "<u4")])
    raw = np.memmap(path, dtype=dtype, mode="r", offset=start) if size else np.empty(0, dtype)
    t0 = int(header.get("t0", 0)) if isinstance(header.get("t0"), int) else 0

    def sample() -> np.ndarray:
        return _records(np.asarray(raw[:CHUNK_EVENTS]), version)

    width, height = resolve_geometry(
        path, f"DAT v{version}", header_geometry(header), sensor, sample
    )

    def chunks() -> Iterator[np.ndarray]:
        clock = TimeUnwrapper(32)
        for a in range(0, len(raw), CHUNK_EVENTS):
            part = np.asarray(raw[a : a + CHUNK_EVENTS])
            ev = _records(part, version)
            ev["t"] = clock.unwrap(part["t"]) + t0
            yield ev

    src = Source("dat", width, height, chunks())
    src.extra["dat_version"] = version
    return src
