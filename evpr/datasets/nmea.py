"""NMEA 0183 GPS logs: fixes from GGA, RMC and GLL sentences (no third-party parser).

Fix times are seconds since the first time-stamped sentence of the file (valid or not), the
convention of the Brisbane-Event-VPR tools (there, ``ROS time = GPS time + video_beginning``).
Time of day wraps at midnight; the wrap is undone. Fixes with latitude or longitude 0, and
fixes repeating the previous position or time, are dropped.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from evpr.core.errors import DatasetError

log = logging.getLogger(__name__)

# sentence type -> (index of time, index of lat, lat hemisphere, lon, lon hemisphere)
_FIELDS = {"GGA": (1, 2, 3, 4, 5), "RMC": (1, 3, 4, 5, 6), "GLL": (5, 1, 2, 3, 4)}


def _checksum_ok(body: str, checksum: str) -> bool:
    value = 0
    for ch in body:
        value ^= ord(ch)
    try:
        return value == int(checksum[:2], 16)
    except ValueError:
        return False


def _degrees(value: str, hemisphere: str, deg_digits: int) -> float | None:
    """``ddmm.mmmm`` / ``dddmm.mmmm`` plus N/S/E/W -> signed decimal degrees."""
    if not value or len(value) < deg_digits + 2:
        return None
    try:
        d = float(value[:deg_digits]) + float(value[deg_digits:]) / 60.0
    except ValueError:
        return None
    return -d if hemisphere in ("S", "W") else d


def _seconds_of_day(value: str) -> float | None:
    if len(value) < 6:
        return None
    try:
        return int(value[0:2]) * 3600 + int(value[2:4]) * 60 + float(value[4:])
    except ValueError:
        return None


def parse_line(line: str) -> tuple[float | None, float | None, float | None] | None:
    """One sentence -> ``(seconds_of_day, lat, lon)`` (parts may be None), or None if not a fix."""
    line = line.strip()
    start = line.find("$")
    if start < 0:
        return None
    line = line[start + 1 :]
    body, _, checksum = line.partition("*")
    if checksum and not _checksum_ok(body, checksum):
        return None
    parts = body.split(",")
    kind = parts[0][-3:]
    if kind not in _FIELDS:
        return None
    it, ila, ins, ilo, iew = _FIELDS[kind]
    if len(parts) <= max(_FIELDS[kind]):
        return None
    return (
        _seconds_of_day(parts[it]),
        _degrees(parts[ila], parts[ins], 2),
        _degrees(parts[ilo], parts[iew], 3),
    )


def read_nmea(path: str | os.PathLike) -> np.ndarray:
    """Fixes of an NMEA log.

    Returns:
        float64 (N, 3): seconds since the file's first time-stamped sentence, latitude and
        longitude in degrees; strictly increasing in time, no zero or repeated positions.

    Raises:
        DatasetError: the file is missing or holds no usable fix.
    """
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read NMEA log ({exc})") from None
    first, offset, prev_tod = None, 0.0, None
    fixes: list[tuple[float, float, float]] = []
    for line in text.splitlines():
        parsed = parse_line(line)
        if parsed is None or parsed[0] is None:
            continue
        tod, lat, lon = parsed
        if prev_tod is not None and tod < prev_tod - 12 * 3600:  # midnight
            offset += 86_400.0
        prev_tod = tod
        t = tod + offset
        if first is None:
            first = t
        if lat is None or lon is None or lat == 0.0 or lon == 0.0:
            continue
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            continue
        if fixes and ((lat, lon) == fixes[-1][1:] or t - first <= fixes[-1][0]):
            continue
        fixes.append((t - first, lat, lon))
    if not fixes:
        raise DatasetError(f"{path}: no GPS fix (GGA/RMC/GLL with non-zero lat/lon)")
    log.debug("%s: %d fixes over %.0f s", path, len(fixes), fixes[-1][0] - fixes[0][0])
    return np.asarray(fixes, dtype=np.float64)
