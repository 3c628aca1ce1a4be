"""The ``mono`` encoding of ``event_camera_msgs/EventPacket`` (event_camera_codecs).

Each event is one 64-bit word (little-endian unless the packet says ``is_bigendian``):

=========  ==========================================================
bits       meaning
=========  ==========================================================
63         polarity (1 = ON)
62..48     ``y`` (15 bits)
47..32     ``x`` (16 bits)
31..0      time offset in **nanoseconds** from the packet's ``time_base``
=========  ==========================================================

So ``t_ns = time_base + offset`` (ROS time in ns when the driver stamps ``time_base`` with
the header time); canonical ``t`` is that in µs, rounded to the nearest µs, as for
``dvs_msgs`` events. Unlike EVT 2.0 / 3.0 the encoding is stateless: each packet decodes on
its own, with its own ``time_base``. Trigger events share the same layout and cannot be told
apart from CD events; the encoding is meant for CD events only.
"""

from __future__ import annotations

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.types import EVENT_DTYPE

WORD_BYTES = 8


def decode_mono(payload: bytes, time_base_ns: int, big_endian: bool = False) -> np.ndarray:
    """Canonical events of one ``mono`` packet.

    Args:
        payload: the packet's ``events`` bytes, 8 per event.
        time_base_ns: the packet's ``time_base`` (ns), added to every offset.
        big_endian: the packet's ``is_bigendian``.

    Returns:
        (N,) :data:`~evpr.events.types.EVENT_DTYPE`, ``t`` in µs (rounded), in packet order.

    Raises:
        EventFormatError: a payload that is not whole 64-bit words.
    """
    if len(payload) % WORD_BYTES:
        raise EventFormatError(
            f"a mono EventPacket of {len(payload)} bytes is not whole 8-byte events"
        )
    words = np.frombuffer(payload, dtype=">u8" if big_endian else "<u8")
    out = np.empty(words.size, dtype=EVENT_DTYPE)
    out["p"] = (words >> np.uint64(63)).astype(np.uint8)
    out["y"] = ((words >> np.uint64(48)) & np.uint64(0x7FFF)).astype(np.uint16)
    out["x"] = ((words >> np.uint64(32)) & np.uint64(0xFFFF)).astype(np.uint16)
    t_ns = (words & np.uint64(0xFFFFFFFF)).astype(np.int64) + np.int64(time_base_ns)
    out["t"] = (t_ns + 500) // 1000
    return out


def encode_mono(events: np.ndarray, time_base_ns: int) -> bytes:
    """The ``mono`` payload of canonical ``events`` against ``time_base_ns`` (their times,
    in µs, times 1000 minus the base, must fit in 32 bits): the inverse of
    :func:`decode_mono`, for tests and tools."""
    dt = events["t"].astype(np.int64) * 1000 - int(time_base_ns)
    if dt.size and (dt.min() < 0 or dt.max() >= 1 << 32):
        raise ValueError("event times do not fit a mono packet's 32-bit ns offset")
    words = (
        (events["p"].astype(np.uint64) << np.uint64(63))
        | (events["y"].astype(np.uint64) << np.uint64(48))
        | (events["x"].astype(np.uint64) << np.uint64(32))
        | dt.astype(np.uint64)
    )
    return words.astype("<u8").tobytes()
