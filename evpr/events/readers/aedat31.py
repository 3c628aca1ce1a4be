"""AEDAT 3.1 (cAER / DV, 2016-2019: DVS128, DAVIS, DVXplorer).

Header lines (:func:`evpr.events.readers.aedat2.parse_aedat_header`): ``#!AER-DAT3.1``,
``#Format: RAW``, ``#Source <id>: <device>`` (re-logged sources keep theirs as ``#-Source``),
``#Start-Time: ...``, then ``#!END-HEADER``. Then typed event packets, little-endian, each a
28-byte header

    int16 eventType, int16 eventSource, int32 eventSize, int32 eventTSOffset,
    int32 eventTSOverflow, int32 eventCapacity, int32 eventNumber, int32 eventValid

followed by ``eventCapacity * eventSize`` bytes. Polarity packets (type 1) hold 8-byte events,
``uint32 data, int32 timestamp``: bit 0 the valid mark, bit 1 polarity (1 = ON), bits 16..2
``y``, bits 31..17 ``x``, origin at the top left; ``t = eventTSOverflow << 31 | timestamp``
(µs). Invalid (filtered-out) events and every other packet type (special, frame, IMU) are
skipped. Only the first ``#Source``'s packets are read.

Geometry: the source's device name (:data:`DEVICES`), else ``sensor``, else the first
packets' bounds (with a warning). Packets are read one at a time and joined into chunks of
about 1 Mi events: memory is bounded by the chunk.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import Sensor, Source, joined, resolve_geometry
from evpr.events.readers.aedat2 import read_aedat_header
from evpr.events.types import EVENT_DTYPE

PACKET_HEADER = np.dtype(
    [
        ("type", "<i2"),
        ("source", "<i2"),
        ("size", "<i4"),
        ("ts_offset", "<i4"),
        ("ts_overflow", "<i4"),
        ("capacity", "<i4"),
        ("number", "<i4"),
        ("valid", "<i4"),
    ]
)
POLARITY_EVENT = 1
POLARITY = np.dtype([("data", "<u4"), ("t", "<i4")])

#: device-name patterns of ``#Source`` lines (lower case) -> (width, height), first match wins
DEVICES: tuple[tuple[str, tuple[int, int]], ...] = (
    (r"dvxplorer[ _-]?(lite|mini)", (320, 240)),
    (r"dvxplorer", (640, 480)),
    (r"davis346", (346, 260)),
    (r"davis240", (240, 180)),
    (r"davis640|davisrgb", (640, 480)),
    (r"davis208", (208, 192)),
    (r"dvs128|edvs|davis128", (128, 128)),
)


def source_of(lines: list[str]) -> tuple[int, str] | None:
    """``(id, device)`` of the first ``#Source <id>: <device>`` line, or None."""
    for line in lines:
        m = re.match(r"Source\s+(\d+):\s*(.*)", line)
        if m:
            return int(m.group(1)), m.group(2).strip()
    return None


def device_geometry(device: str) -> tuple[int, int] | None:
    name = device.lower()
    return next((wh for pattern, wh in DEVICES if re.search(pattern, name)), None)


def _packets(path: Path, offset: int, source: int | None) -> Iterator[np.ndarray]:
    """The valid polarity events (canonical) of each polarity packet of ``source``."""
    with path.open("rb") as f:
        f.seek(offset)
        index = 0
        while True:
            head = f.read(PACKET_HEADER.itemsize)
            if not head:
                return
            if len(head) < PACKET_HEADER.itemsize:
                raise EventFormatError(
                    f"{path}: truncated AEDAT 3.1 packet header (packet {index})"
                )
            h = np.frombuffer(head, PACKET_HEADER)[0]
            size, capacity = int(h["size"]), int(h["capacity"])
            if size <= 0 or capacity < 0 or int(h["type"]) < 0:
                raise EventFormatError(
                    f"{path}: corrupt AEDAT 3.1 packet {index} (type {int(h['type'])}, event "
                    f"size {size}, capacity {capacity})"
                )
            body = f.read(size * capacity)
            if len(body) < size * capacity:
                raise EventFormatError(f"{path}: truncated AEDAT 3.1 packet {index}")
            index += 1
            if int(h["type"]) != POLARITY_EVENT or (source is not None and h["source"] != source):
                continue
            if size != POLARITY.itemsize:
                raise EventFormatError(
                    f"{path}: AEDAT 3.1 polarity packet {index - 1} has {size}-byte events, not 8"
                )
            rec = np.frombuffer(body, POLARITY)
            rec = rec[(rec["data"] & 1) == 1]
            out = np.empty(rec.size, dtype=EVENT_DTYPE)
            d = rec["data"]
            out["x"], out["y"], out["p"] = d >> 17, (d >> 2) & 0x7FFF, (d >> 1) & 1
            out["t"] = (np.int64(int(h["ts_overflow"])) << 31) | rec["t"].astype(np.int64)
            yield out


def open_aedat31(path: Path, sensor: Sensor | None = None) -> Source:
    """Open an AEDAT 3.1 file: header, source, geometry; stream its polarity events."""
    version, lines, offset = read_aedat_header(path)
    if version != "3.1":
        raise EventFormatError(
            f"{path}: AEDAT {version} is not supported (AEDAT 2.0, 3.1 and 4.0 are; DV "
            "converts older files to AEDAT 4.0)"
        )
    fmt_line = next((ln for ln in lines if ln.startswith("Format:")), "Format: RAW")
    if fmt_line.split(":", 1)[1].strip().upper() != "RAW":
        raise EventFormatError(f"{path}: AEDAT 3.1 '{fmt_line}' is not supported, only RAW")
    src_line = source_of(lines)
    source = src_line[0] if src_line else None
    geo = device_geometry(src_line[1]) if src_line else None

    def sample() -> np.ndarray:
        return next(joined(_packets(path, offset, source), 1 << 16), np.empty(0, EVENT_DTYPE))

    width, height = resolve_geometry(path, "AEDAT 3.1", geo, sensor, sample)
    src = Source("aedat31", width, height, joined(_packets(path, offset, source)))
    src.extra.update(aedat_source=src_line[1] if src_line else None)
    return src
