"""Decoding ``POST /localize`` bodies into canonical events, by ``Content-Type``.

| Content-Type | body | geometry |
|---|---|---|
| ``application/json`` | ``{"sensor": {"width", "height"}, "events": {"x", "y", "t", "p"}, ...options}`` | in the body |
| ``application/x-npy`` | a ``.npy`` structured array with fields x, y, t, p | query ``width``, ``height`` |
| ``application/octet-stream`` | packed little-endian 13-byte records: ``u16 x, u16 y, i64 t [us], u8 p`` (no padding; numpy ``evpr.events.EVENT_DTYPE``) | query ``width``, ``height`` |
| ``application/x-evt3``, ``application/x-evt2``, ``application/x-evt21`` | a Prophesee RAW chunk, ``%`` header optional | query, else header (geometry line, plugin name, system ID), else event bounds |

Every failure raises :class:`DecodeError` with the HTTP status to answer (413, 415 or 422).
"""

from __future__ import annotations

import io
import json

import numpy as np
from pydantic import ValidationError

from evpr.core.errors import EvprError
from evpr.events.types import EVENT_DTYPE, EventStream, from_columns, validate_events
from service.schemas import LocalizeJsonIn

CONTENT_TYPES = (
    "application/json",
    "application/x-npy",
    "application/octet-stream",
    "application/x-evt3",
    "application/x-evt2",
    "application/x-evt21",
)


class DecodeError(Exception):
    """A body that cannot be decoded; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


def media_type(content_type: str | None) -> str:
    """``"application/json; charset=utf-8"`` -> ``"application/json"``."""
    return (content_type or "").split(";")[0].strip().lower()


def _geometry(width: int | None, height: int | None, what: str) -> tuple[int, int]:
    if width is None or height is None:
        raise DecodeError(
            422, f"{what} bodies need the sensor geometry: query parameters width and height"
        )
    if width <= 0 or height <= 0 or width > 65535 or height > 65535:
        raise DecodeError(422, f"invalid sensor geometry {width}x{height} (1..65535 pixels)")
    return int(width), int(height)


def _check_range(columns: dict[str, np.ndarray], width: int, height: int) -> None:
    """Bounds of x, y given as wider integers or floats, before they are packed into uint16
    (where 65536 would wrap to 0 and slip past the sensor check)."""
    for name, size in (("x", width), ("y", height)):
        col = columns[name]
        if col.size == 0:
            continue
        lo, hi = col.min(), col.max()
        if lo < 0:
            i = int(np.argmin(col))
            raise DecodeError(422, f"invalid events: negative {name}={lo} at index {i}")
        if hi >= size:
            i = int(np.argmax(col))
            raise DecodeError(
                422,
                f"invalid events: {name}={hi} at index {i} is outside the {width}x{height} sensor",
            )


def _check_limit(n: int, max_events: int | None) -> None:
    if max_events is not None and n > max_events:
        raise DecodeError(413, f"{n} events exceed the limit of {max_events} events a request")


def _validated(events: np.ndarray, width: int, height: int, max_events: int | None) -> EventStream:
    _check_limit(len(events), max_events)
    try:
        events = validate_events(events, width, height, sort=False)
    except EvprError as exc:
        raise DecodeError(422, f"invalid events: {exc}") from None
    if events.size == 0:
        raise DecodeError(422, "the request holds no events")
    return EventStream(events, width, height)


def decode_json(body: bytes, max_events: int | None = None) -> tuple[EventStream, dict]:
    """JSON body -> (events, the options the body sets explicitly)."""
    try:
        raw = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DecodeError(422, f"malformed JSON: {exc}") from None
    try:
        req = LocalizeJsonIn.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(body)"
        raise DecodeError(422, f"invalid request field {loc!r}: {first['msg']}") from None
    cols = req.events
    _check_limit(len(cols.t), max_events)
    w, h = req.sensor.width, req.sensor.height
    try:
        arrays = {k: np.asarray(getattr(cols, k), dtype=np.int64) for k in ("x", "y", "t", "p")}
    except OverflowError:
        raise DecodeError(422, "invalid events: a value does not fit in 64 bits") from None
    _check_range(arrays, w, h)
    try:
        events = from_columns(arrays)
    except EvprError as exc:
        raise DecodeError(422, f"invalid events: {exc}") from None
    options = req.model_dump(exclude={"sensor", "events"}, exclude_unset=True)
    return _validated(events, w, h, max_events), options


def decode_npy(
    body: bytes, width: int | None, height: int | None, max_events: int | None = None
) -> EventStream:
    """``.npy`` structured array (fields x, y, t, p, any integer types) -> events."""
    w, h = _geometry(width, height, "application/x-npy")
    try:
        arr = np.load(io.BytesIO(body), allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, EOFError, OSError... on garbage
        raise DecodeError(422, f"not a valid .npy array: {exc}") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.names is None:
        raise DecodeError(422, "the .npy array must be structured with fields x, y, t, p")
    missing = [k for k in ("x", "y", "t", "p") if k not in arr.dtype.names]
    if missing:
        raise DecodeError(422, f"the .npy array lacks the fields {', '.join(missing)}")
    arr = arr.reshape(-1)
    _check_limit(len(arr), max_events)
    if arr.dtype != EVENT_DTYPE:
        bad = [k for k in ("x", "y", "t", "p") if arr.dtype[k].kind not in "iub"]
        if bad:
            raise DecodeError(
                422, f"the .npy fields {', '.join(bad)} must be integers, got dtype {arr.dtype}"
            )
        _check_range({k: arr[k] for k in ("x", "y")}, w, h)
    return _validated(arr, w, h, max_events)


def decode_packed(
    body: bytes, width: int | None, height: int | None, max_events: int | None = None
) -> EventStream:
    """Packed 13-byte records (:data:`evpr.events.EVENT_DTYPE`) -> events (zero copy)."""
    w, h = _geometry(width, height, "application/octet-stream")
    if len(body) % EVENT_DTYPE.itemsize:
        raise DecodeError(
            422,
            f"octet-stream body of {len(body)} bytes is not a whole number of "
            f"{EVENT_DTYPE.itemsize}-byte event records",
        )
    _check_limit(len(body) // EVENT_DTYPE.itemsize, max_events)
    return _validated(np.frombuffer(body, dtype=EVENT_DTYPE), w, h, max_events)


def decode_raw(
    body: bytes,
    kind: str,
    width: int | None,
    height: int | None,
    max_events: int | None = None,
) -> EventStream:
    """Prophesee EVT 3.0 / 2.0 chunk, with or without its ``%`` header.

    The geometry comes from the query parameters, else from the header (its geometry line, else
    the sensor its plugin name or system ID names), else from the events' bounds (logged as a
    warning); when the query and the header both give it they must agree (the decoder checks).
    """
    from evpr.events.readers.prophesee_raw import decode_raw_chunk

    if (width is None) != (height is None):
        raise DecodeError(422, "give both query parameters width and height, or neither")
    if width is not None:
        _geometry(width, height, f"application/x-{kind}")
    try:
        events, w, h, _how = decode_raw_chunk(kind, body, width, height)
    except EvprError as exc:
        raise DecodeError(422, f"invalid {kind.upper()} data: {exc}") from None
    _check_limit(len(events), max_events)
    if events.size == 0:
        raise DecodeError(422, f"the {kind.upper()} chunk holds no timed events")
    return EventStream(events, w, h)  # the decoder returns validated events


def decode_body(
    content_type: str | None,
    body: bytes,
    width: int | None,
    height: int | None,
    max_events: int | None = None,
) -> tuple[EventStream, dict]:
    """Dispatch on the media type; returns (events, options the body sets).

    Raises:
        DecodeError: 415 unknown media type, 413 more than ``max_events`` events, 422 otherwise.
    """
    kind = media_type(content_type)
    if kind not in CONTENT_TYPES:
        raise DecodeError(
            415,
            f"unsupported Content-Type {kind or '(none)'!r}; use one of {', '.join(CONTENT_TYPES)}",
        )
    if not body:
        raise DecodeError(422, "empty request body")
    if kind == "application/json":
        return decode_json(body, max_events)
    if kind == "application/x-npy":
        return decode_npy(body, width, height, max_events), {}
    if kind == "application/octet-stream":
        return decode_packed(body, width, height, max_events), {}
    return decode_raw(body, kind.rsplit("-", 1)[1], width, height, max_events), {}
