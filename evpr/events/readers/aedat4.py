"""AEDAT 4.0 (iniVation DV: DAVIS346, DVXplorer), decoded with the ``aedat`` package.

An AEDAT 4.0 file is a header, an XML description of its streams (events, frames, IMU,
triggers; each event stream gives its ``sizeX`` / ``sizeY``), then LZ4/zstd-compressed
flatbuffer packets. ``aedat`` (a Rust extension, the same decoder faery uses) yields the
packets one at a time, so the reader streams; only the first event stream is read.
Timestamps are the camera's absolute µs (Unix epoch).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import Sensor, Source, resolve_geometry
from evpr.events.types import EVENT_DTYPE

log = logging.getLogger(__name__)


def _decoder(path: Path):
    try:
        import aedat
    except ImportError as exc:  # pragma: no cover - aedat is a dependency of the readers
        raise EventFormatError(
            f"{path}: reading AEDAT 4.0 needs the 'aedat' package (pip install aedat)"
        ) from exc
    try:
        return aedat.Decoder(str(path))
    except (RuntimeError, OSError, ValueError) as exc:
        raise EventFormatError(f"{path}: not a readable AEDAT 4.0 file ({exc})") from None


def open_aedat4(path: Path, sensor: Sensor | None = None) -> Source:
    """Open an AEDAT 4.0 file; geometry comes from its first event stream."""
    decoder = _decoder(path)
    streams = decoder.id_to_stream()
    ids = sorted(i for i, s in streams.items() if s.get("type") == "events")
    if not ids:
        kinds = ", ".join(f"{i}: {s.get('type')}" for i, s in sorted(streams.items()))
        raise EventFormatError(f"{path}: the AEDAT 4.0 file has no event stream ({kinds})")
    if len(ids) > 1:
        log.warning("%s: %d event streams; reading stream %d only", path, len(ids), ids[0])
    sid = ids[0]
    info = streams[sid]
    geo = (int(info["width"]), int(info["height"])) if info.get("width") else None
    width, height = resolve_geometry(path, "AEDAT 4.0", geo, sensor)

    def chunks() -> Iterator[np.ndarray]:
        it = iter(decoder)
        while True:
            try:
                packet = next(it)
            except StopIteration:
                return
            except (RuntimeError, OSError, ValueError) as exc:
                raise EventFormatError(
                    f"{path}: truncated or corrupt AEDAT 4.0 packet ({exc})"
                ) from None
            if packet.get("stream_id") != sid or "events" not in packet:
                continue
            raw = packet["events"]
            out = np.empty(raw.size, dtype=EVENT_DTYPE)
            out["x"] = raw["x"]
            out["y"] = raw["y"]
            out["t"] = raw["t"].astype(np.int64)
            out["p"] = raw["on"]
            yield out

    return Source("aedat4", width, height, chunks())
