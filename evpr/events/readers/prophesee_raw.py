"""Prophesee RAW files (EVT 2.0 / EVT 3.0) and the byte-chunk decoders used by the service.

The file is read in chunks of :data:`CHUNK_BYTES` and fed to the stateful decoder, so memory
stays bounded and time wraps are tracked across the whole file.

Geometry, in order: ``sensor`` when given (``--sensor``, the service's query parameters); the
header's ``% geometry`` / ``% format ...;width=;height=`` lines; the sensor its plugin name or
system ID names (:mod:`evpr.events.readers.sensors`); else the events' bounds (of the first
chunk, rounded up to a standard sensor), with a warning.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.readers._common import CorruptEventsError, Sensor, Source, resolve_geometry
from evpr.events.readers.evt2 import Evt2Decoder
from evpr.events.readers.evt3 import Evt3Decoder
from evpr.events.readers.evt21 import Evt21Decoder
from evpr.events.readers.raw_header import header_geometry, parse_raw_header
from evpr.events.readers.sensors import geometry_from_bounds, sensor_from_header
from evpr.events.types import validate_events

log = logging.getLogger(__name__)

CHUNK_BYTES = 8 << 20
_HEADER_PROBE = 1 << 16
#: Decoding grid while the geometry is unknown: EVT 2.0 / 3.0 addresses have 11 bits.
_PROVISIONAL = (2048, 2048)
DECODERS = {"evt2": Evt2Decoder, "evt21": Evt21Decoder, "evt3": Evt3Decoder}
_NAMES = {"evt2": "EVT 2.0", "evt21": "EVT 2.1", "evt3": "EVT 3.0"}
#: The largest header ``t0`` (µs): far beyond any clock, and with the decoded times (< 2**40
#: µs after unwrapping) still inside int64.
MAX_T0_US = 2**62


def make_decoder(
    version: str, width: int, height: int, t0: int = 0
) -> Evt2Decoder | Evt21Decoder | Evt3Decoder:
    """A stateful decoder for ``version`` (``"evt2"``, ``"evt21"`` or ``"evt3"``); a ``t0``
    whose timestamps would overflow int64 µs is a bad header (:class:`EventFormatError`)."""
    if abs(int(t0)) >= MAX_T0_US:
        raise EventFormatError(f"'% t0 {t0}' is out of range (|t0| < 2**62 us)")
    try:
        return DECODERS[version](width, height, t0)
    except KeyError:
        raise EventFormatError(
            f"unsupported Prophesee encoding {version!r} (supported: evt2, evt21, evt3)"
        ) from None


def open_raw(path: Path, sensor: Sensor | None = None) -> Source:
    """Open a RAW file: parse its header, resolve geometry, stream its events."""
    with path.open("rb") as f:
        head = f.read(_HEADER_PROBE)
    header, offset = parse_raw_header(head)
    if not header:
        raise EventFormatError(f"{path}: no Prophesee '%' header at the start of the file")
    version = header.get("version")
    if version is None:
        raise EventFormatError(
            f"{path}: the '%' header does not say the encoding (no '% evt 3.0' or "
            "'% format EVT3' line)"
        )
    if version not in DECODERS:
        raise EventFormatError(f"{path}: unsupported Prophesee encoding {version!r}")
    size = path.stat().st_size
    if size <= offset:
        raise EventFormatError(f"{path}: the file has a header but no event data (empty)")
    geo, how = header_geometry(header), "header"
    if sensor is not None and geo is None:
        how = "given"
    elif geo is None:
        with path.open("rb") as f:
            f.seek(offset)
            first = f.read(CHUNK_BYTES)
        *geo, how = infer_geometry(version, header, first, header.get("t0", 0), str(path))
    width, height = resolve_geometry(path, f"RAW {_NAMES[version]}", geo, sensor)
    decoder = make_decoder(version, width, height, header.get("t0", 0))
    src = Source(version, width, height, iter(()))
    src.extra["geometry_from"] = how
    src.chunks = _chunks(path, offset, decoder, src)
    return src


def _chunks(path: Path, offset: int, decoder, src: Source) -> Iterator[np.ndarray]:
    with path.open("rb") as f:
        f.seek(offset)
        while True:
            data = f.read(CHUNK_BYTES)
            if not data:
                break
            yield decoder.decode(data)
    try:
        decoder.finish()
    except EventFormatError as exc:
        raise EventFormatError(f"{path}: {exc}") from None
    src.extra["triggers"] = decoder.trigger_array()
    src.extra["dropped_untimed"] = decoder.dropped_untimed


def infer_geometry(
    version: str, header: dict, payload: bytes, t0: int = 0, what: str = "RAW data"
) -> tuple[int, int, str]:
    """Geometry of RAW data whose header gives none: ``(width, height, how)``.

    ``how`` names the source: the header line naming the sensor, or ``"event bounds"`` (the
    bounds of ``payload``'s events rounded up to a standard sensor, logged as a warning).
    """
    known = sensor_from_header(header)
    if known is not None:
        w, h, why = known
        log.info("%s: no geometry line; %s is a %dx%d sensor", what, why, w, h)
        return w, h, why
    dec = make_decoder(version, *_PROVISIONAL, t0)
    events = dec.decode(payload)
    w, h = geometry_from_bounds(events)
    log.warning(
        "%s: the header names no sensor geometry; %dx%d inferred from the events' bounds "
        "(pass --sensor WxH, or width/height, if that is wrong)",
        what,
        w,
        h,
    )
    return w, h, "event bounds"


def decode_raw_chunk(
    version: str, data: bytes, width: int | None = None, height: int | None = None
) -> tuple[np.ndarray, int, int, str]:
    """One RAW byte chunk (``%`` header optional): ``(events, width, height, how)``.

    The geometry: ``width``/``height`` when given (they must agree with a header that gives
    one), else the header's, else :func:`infer_geometry`; ``how`` is ``"given"``,
    ``"header"`` or what :func:`infer_geometry` says. The events are validated for it.
    """
    what = f"{_NAMES.get(version, version)} data"
    data = bytes(data)
    if not data:
        raise EventFormatError(f"{what}: empty body")
    header, offset = parse_raw_header(data)
    if header.get("version") not in (None, version):
        raise EventFormatError(f"{what}: the header says {header['version']}, not {version}")
    geo = header_geometry(header)
    if width is not None and height is not None:
        how = "given"
        if geo is not None and geo != (width, height):
            raise EventFormatError(
                f"{what}: the header says the sensor is {geo[0]}x{geo[1]}, not {width}x{height}"
            )
    elif geo is not None:
        (width, height), how = geo, "header"
    else:
        width, height, how = infer_geometry(version, header, data[offset:], header.get("t0", 0))
    decoder = make_decoder(version, width, height, header.get("t0", 0))
    events = decoder.decode(data[offset:])
    decoder.finish()
    try:
        return validate_events(events, width, height), int(width), int(height), how
    except EventValidationError as exc:
        raise CorruptEventsError(f"{what}: corrupt data or wrong sensor geometry: {exc}") from None


def decode_evt3(data: bytes, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Decode one EVT 3.0 byte chunk (with or without a ``%`` header) to canonical events.

    Args:
        data: EVT 3.0 words, little-endian, optionally preceded by a RAW ``%`` header.
        width, height: sensor geometry; may be omitted when the header gives it. When both are
            given they must agree.

    Returns:
        Validated canonical events, shape (N,), sorted by t. Words before the chunk's first
        TIME_HIGH carry no time and are dropped; without a ``% t0`` header times are the
        sensor's 24-bit clock (plus wraps inside the chunk).

    Raises:
        EventFormatError: empty or truncated data, geometry missing or contradicting the
            header, corrupt words (events outside the sensor: ``CorruptEventsError``, also an
            ``EventValidationError``).
    """
    return decode_raw_chunk("evt3", data, width, height)[0]


def decode_evt2(data: bytes, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Decode one EVT 2.0 byte chunk (with or without a ``%`` header); see :func:`decode_evt3`."""
    return decode_raw_chunk("evt2", data, width, height)[0]


def decode_evt21(data: bytes, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Decode one EVT 2.1 byte chunk (with or without a ``%`` header); see :func:`decode_evt3`."""
    return decode_raw_chunk("evt21", data, width, height)[0]
