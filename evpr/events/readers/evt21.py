"""Prophesee EVT 2.1: a stateful, vectorised numpy decoder.

EVT 2.1 is a stream of 64-bit little-endian words; the top 4 bits give the type:

====  ==============  ===============================================================
type  name            payload
====  ==============  ===============================================================
0x0   EVT_NEG         bits 59..54 time bits 5..0, bits 53..43 x (a multiple of 32),
                      bits 42..32 y, bits 31..0 a mask: bit i is an OFF event at x + i
0x1   EVT_POS         same, ON polarity
0x8   EVT_TIME_HIGH   bits 59..32: time bits 33..6 (µs)
0xA   EXT_TRIGGER     bits 59..54 time bits 5..0, bits 44..40 id, bit 32 edge value
0xE   OTHERS, 0xF CONTINUED: ignored
====  ==============  ===============================================================

Time is kept as in EVT 2.0 (34 bits, wraps counted, non-decreasing); CD words before the
first TIME_HIGH are dropped. Events of one word share its time and come out in x order.
Mask bits past the sensor's width are dropped (as for EVT 3.0 vectors).
"""

from __future__ import annotations

import numpy as np

from evpr.errors import EventFormatError
from evpr.events.readers._evtcommon import TRIGGER_DTYPE, last_before, running_max, unwrap
from evpr.events.types import EVENT_DTYPE

_PERIOD = 1 << 28  # TIME_HIGH counter range (units of 64 µs)


class Evt21Decoder:
    """Decode an EVT 2.1 word stream fed in byte chunks of any size (see the module)."""

    def __init__(self, width: int, height: int, t0: int = 0) -> None:
        self.width, self.height, self.t0 = int(width), int(height), int(t0)
        self._carry = b""
        self._raw_high: int | None = None
        self._overflows = 0
        self._high = -1
        self._t = 0
        self.triggers: list[np.ndarray] = []
        self.dropped_untimed = 0

    def decode(self, data: bytes) -> np.ndarray:
        """Decode the next bytes; returns canonical CD events (not validated)."""
        buf = self._carry + bytes(data) if self._carry else data
        n = len(buf) // 8
        self._carry = bytes(buf[8 * n :])
        if n == 0:
            return np.empty(0, dtype=EVENT_DTYPE)
        w = np.frombuffer(buf, dtype="<u8", count=n)
        typ = (w >> np.uint64(60)).astype(np.int64)
        upper = (w >> np.uint64(32)).astype(np.int64)  # bits 63..32
        hi_pos = np.flatnonzero(typ == 0x8)
        hi_raw = upper[hi_pos] & 0x0FFFFFFF
        hi_full = unwrap(hi_raw, self._raw_high, self._overflows, _PERIOD) * _PERIOD + hi_raw
        timed = np.flatnonzero((typ <= 0x1) | (typ == 0xA))
        hk = last_before(hi_pos, timed)
        high = np.where(hk >= 0, hi_full[np.maximum(hk, 0)] if hi_pos.size else 0, self._high)
        has_time = high >= 0
        up = upper[timed]
        t = running_max(high * 64 + ((up >> 22) & 0x3F), self._t)
        if hi_pos.size:
            self._raw_high = int(hi_raw[-1])
            self._overflows = int(hi_full[-1] // _PERIOD)
            self._high = int(hi_full[-1])
        if has_time.any():
            self._t = int(t[has_time][-1])

        is_cd = typ[timed] <= 0x1
        trig = ~is_cd & has_time
        if trig.any():
            tr = np.empty(int(trig.sum()), dtype=TRIGGER_DTYPE)
            tr["t"] = t[trig] + self.t0
            tr["id"] = (up[trig] >> 8) & 0x1F
            tr["value"] = up[trig] & 1
            self.triggers.append(tr)
        keep = is_cd & has_time
        masks = (w[timed][keep] & np.uint64(0xFFFFFFFF)).astype(np.uint32)
        self.dropped_untimed += int(
            np.unpackbits(
                (w[timed][is_cd & ~has_time] & np.uint64(0xFFFFFFFF)).astype("<u4").view(np.uint8)
            ).sum()
        )
        bits = np.unpackbits(masks.astype("<u4").view(np.uint8), bitorder="little")
        word, bit = np.divmod(np.flatnonzero(bits), 32)
        cu = up[keep]
        x = ((cu >> 11) & 0x7FF)[word] + bit
        inside = x < self.width
        word, x = word[inside], x[inside]
        out = np.empty(word.size, dtype=EVENT_DTYPE)
        out["x"] = x
        out["y"] = (cu & 0x7FF)[word]
        out["t"] = t[keep][word] + self.t0
        out["p"] = ((cu >> 28) & 1)[word]
        return out

    def finish(self) -> None:
        """Raise :class:`EventFormatError` if the stream ended inside a 64-bit word."""
        if self._carry:
            raise EventFormatError(
                f"truncated EVT 2.1 stream: it ends with {len(self._carry)} byte(s) of a 64-bit word"
            )

    def trigger_array(self) -> np.ndarray:
        """All trigger events decoded so far, :data:`TRIGGER_DTYPE`."""
        if not self.triggers:
            return np.empty(0, dtype=TRIGGER_DTYPE)
        return np.concatenate(self.triggers)
