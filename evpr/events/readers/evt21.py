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

from evpr.events.readers.evt2 import Evt2Decoder
from evpr.events.types import EVENT_DTYPE


class Evt21Decoder(Evt2Decoder):
    """Decode an EVT 2.1 word stream fed in byte chunks of any size (see the module). The
    upper half of a word is laid out as an EVT 2.0 word (time, triggers and state are
    EVT 2.0's); the lower half is the CD words' mask."""

    WORD_BYTES = 8
    NAME = "EVT 2.1"

    def decode(self, data: bytes) -> np.ndarray:
        """Decode the next bytes; returns canonical CD events (not validated)."""
        w = self._words(data)
        if w.size == 0:
            return np.empty(0, dtype=EVENT_DTYPE)
        upper = (w >> np.uint64(32)).astype(np.uint32)  # bits 63..32
        timed, t, keep, untimed = self._timed(upper)
        low = (w[timed] & np.uint64(0xFFFFFFFF)).astype("<u4")
        self.dropped_untimed += int(np.unpackbits(low[untimed].view(np.uint8)).sum())
        bits = np.unpackbits(low[keep].view(np.uint8), bitorder="little")
        word, bit = np.divmod(np.flatnonzero(bits), 32)
        cu = upper[timed][keep]
        x = ((cu >> 11) & 0x7FF)[word] + bit
        inside = x < self.width
        word, x = word[inside], x[inside]
        out = np.empty(word.size, dtype=EVENT_DTYPE)
        out["x"] = x
        out["y"] = (cu & 0x7FF)[word]
        out["t"] = t[keep][word] + self.t0
        out["p"] = ((cu >> 28) & 1)[word]
        return out
