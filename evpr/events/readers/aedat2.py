"""AEDAT 2.0 (jAER, 2010 on: DVS128, DAVIS240/346/640), and the header shared with 3.1.

An AEDAT file starts with ASCII header lines ``#...\\r\\n``, the first of which is the version
line ``#!AER-DATx.y``. AEDAT 2.0 then holds big-endian 8-byte records, ``int32 address,
int32 timestamp`` (µs, a 32-bit counter: wraps are counted as for DAT files). The address
means what the recording's jAER chip class (``# AEChip: ...``) says; two layouts cover the
chips users have (jAER's ``DVS128`` and ``DavisChip`` extractors):

==========  ===================================================================
layout      polarity (CD) event
==========  ===================================================================
``dvs128``  bit 15 = 0 (1: an external event, skipped); ``y`` bits 14..8, ``x`` bits
            7..1, bit 0 the raw polarity, 0 = ON (jAER flips it)
``davis``   bit 31 = 0 (1: an APS / IMU sample, skipped), bits 11..10 not ``01``
            (an external event, skipped); ``y`` bits 30..22, ``x`` bits 21..12, bit 11
            polarity, 1 = ON
==========  ===================================================================

jAER puts (0, 0) at the bottom left and receives ``x`` mirrored; canonical events have it at
the top left, so ``x = W - 1 - x_raw`` and ``y = H - 1 - y_raw`` in both layouts. The
geometry and layout come from the ``AEChip`` class (:data:`CHIPS`); without that line, the
layout is ``davis`` when any address uses bits above 15, and the geometry is ``sensor``, else
the raw addresses' bounds rounded up to a standard sensor (with a warning).

Chunks of 1 Mi records are memory-mapped: memory is bounded by the chunk, not the file.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import Sensor, Source, TimeUnwrapper, resolve_geometry
from evpr.events.types import EVENT_DTYPE

CHUNK_RECORDS = 1 << 20
_HEADER_PROBE = 1 << 20
RECORD = np.dtype([("address", ">u4"), ("t", ">u4")])

#: jAER chip class names (lower case, without the package) -> (layout, width, height)
CHIPS: dict[str, tuple[str, int, int]] = {
    "dvs128": ("dvs128", 128, 128),
    "tmpdiff128": ("dvs128", 128, 128),
    "dvs128andcochleaams1b": ("dvs128", 128, 128),
    "davis240a": ("davis", 240, 180),
    "davis240b": ("davis", 240, 180),
    "davis240c": ("davis", 240, 180),
    "dvs240": ("davis", 240, 180),
    "davis346a": ("davis", 346, 260),
    "davis346b": ("davis", 346, 260),
    "davis346blue": ("davis", 346, 260),
    "davis346red": ("davis", 346, 260),
    "davis346cbsi": ("davis", 346, 260),
    "davis346zynq": ("davis", 346, 260),
    "davis640": ("davis", 640, 480),
    "davisrgbw640": ("davis", 640, 480),
    "davis128": ("davis", 128, 128),
    "davis208pixelparade": ("davis", 208, 192),
}


def parse_aedat_header(head: bytes) -> tuple[str, list[str], int]:
    """``(version, lines, payload_offset)`` of an AEDAT file's ``#`` header.

    ``version`` is the ``#!AER-DAT`` line's ``x.y``; ``lines`` the header lines without ``#``
    and line ending. The header ends at ``#!END-HEADER`` (3.1) or at the first line that does
    not start with ``#`` (2.0).

    Raises:
        EventFormatError: no version line, or a header longer than the bytes given.
    """
    m = re.match(rb"#!AER-DAT(\d+\.\d+)\r?\n", head)
    if not m:
        raise EventFormatError("no '#!AER-DATx.y' version line at the start of the file")
    version, pos, lines = m.group(1).decode(), m.end(), []
    while pos < len(head) and head[pos : pos + 1] == b"#":
        end = head.find(b"\n", pos)
        if end < 0:
            raise EventFormatError("the AEDAT header is not terminated (no end of line)")
        line = head[pos + 1 : end].rstrip(b"\r").decode("latin-1")
        pos = end + 1
        if line == "!END-HEADER":
            break
        lines.append(line)
    return version, lines, pos


def read_aedat_header(path: Path) -> tuple[str, list[str], int]:
    """:func:`parse_aedat_header` of the file's first MiB, errors naming ``path``."""
    with path.open("rb") as f:
        head = f.read(_HEADER_PROBE)
    try:
        return parse_aedat_header(head)
    except EventFormatError as exc:
        raise EventFormatError(f"{path}: {exc}") from None


def chip_of(lines: list[str]) -> str | None:
    """The jAER chip class named by ``# AEChip: a.b.Davis346B`` (its last part), or None."""
    for line in lines:
        m = re.match(r"\s*AEChip:\s*(\S+)", line)
        if m:
            return m.group(1).rsplit(".", 1)[-1]
    return None


def _fields(part: np.ndarray, layout: str):
    """``(keep, x_raw, y_raw, p)`` of the CD records among ``part`` (``keep``: which)."""
    a = part["address"]
    if layout == "dvs128":
        keep = (a & 0x8000) == 0
        a = a[keep]
        return keep, (a >> 1) & 0x7F, (a >> 8) & 0x7F, 1 - (a & 1)
    keep = ((a & 0x80000000) == 0) & ((a & 0xC00) != 0x400)
    a = a[keep]
    return keep, (a >> 12) & 0x3FF, (a >> 22) & 0x1FF, (a >> 11) & 1


def _decode(part: np.ndarray, layout: str, size: tuple[int, int] | None) -> np.ndarray:
    """Canonical events of the CD records among ``part``, t left raw; mirrored into a
    ``size = (W, H)`` sensor with the origin at the top left, or unmirrored for None."""
    keep, xr, yr, p = _fields(part, layout)
    out = np.empty(xr.size, dtype=EVENT_DTYPE)
    if size is None:
        out["x"], out["y"] = xr, yr
    else:
        # an address outside the sensor (a wrong geometry) is left out of range for validation
        w, h = size
        out["x"] = np.where(xr < w, w - 1 - xr.astype(np.int64), 65535)
        out["y"] = np.where(yr < h, h - 1 - yr.astype(np.int64), 65535)
    out["p"] = p
    out["t"] = part["t"][keep].astype(np.int64)
    return out


def open_aedat2(path: Path, sensor: Sensor | None = None) -> Source:
    """Open an AEDAT 2.0 file: header, chip, geometry; stream its polarity events."""
    version, lines, offset = read_aedat_header(path)
    if version != "2.0":
        raise EventFormatError(f"{path}: AEDAT {version}, not 2.0")
    size = path.stat().st_size - offset
    if size % RECORD.itemsize:
        raise EventFormatError(
            f"{path}: truncated AEDAT 2.0 file: {size} bytes of records is not a multiple of 8"
        )
    raw = np.memmap(path, RECORD, mode="r", offset=offset) if size else np.empty(0, RECORD)
    chip = chip_of(lines)
    known = CHIPS.get((chip or "").lower())
    if known is not None:
        layout, geo = known[0], known[1:]
    else:
        sample = np.asarray(raw[:CHUNK_RECORDS])
        layout = "davis" if sample.size and int(sample["address"].max()) > 0xFFFF else "dvs128"
        geo = None

    def unmirrored() -> np.ndarray:  # the raw addresses' bounds, for the geometry
        return _decode(np.asarray(raw[:CHUNK_RECORDS]), layout, None)

    width, height = resolve_geometry(path, "AEDAT 2.0", geo, sensor, unmirrored)

    def chunks() -> Iterator[np.ndarray]:
        clock = TimeUnwrapper(32)
        for a in range(0, len(raw), CHUNK_RECORDS):
            ev = _decode(np.asarray(raw[a : a + CHUNK_RECORDS]), layout, (width, height))
            ev["t"] = clock.unwrap(ev["t"])
            yield ev

    src = Source("aedat2", width, height, chunks())
    src.extra.update(aedat_chip=chip, aedat_layout=layout)
    return src
