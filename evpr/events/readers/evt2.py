"""Prophesee EVT 2.0: a stateful, vectorised numpy decoder and a simple encoder.

EVT 2.0 is a stream of 32-bit little-endian words; the top 4 bits give the type:

====  ==============  ==========================================================
type  name            payload
====  ==============  ==========================================================
0x0   CD_OFF          bits 27..22 time bits 5..0, bits 21..11 x, bits 10..0 y
0x1   CD_ON           same, ON polarity
0x8   EVT_TIME_HIGH   bits 27..0: time bits 33..6 (µs)
0xA   EXT_TRIGGER     bits 27..22 time bits 5..0, bits 12..8 id, bit 0 edge value
0xE   OTHERS, 0xF CONTINUED: ignored
====  ==============  ==========================================================

Time is 34 bits (wraps every 2**34 µs, 4.8 h): a TIME_HIGH that drops by more than half its
range counts one wrap; time is kept non-decreasing. CD words before the first TIME_HIGH
are dropped. State is carried across chunks.
"""

from __future__ import annotations

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._evtcommon import TRIGGER_DTYPE, last_before, running_max, steps, unwrap
from evpr.events.types import EVENT_DTYPE

_PERIOD = 1 << 28  # TIME_HIGH counter range (units of 64 µs)


class Evt2Decoder:
    """Decode an EVT 2.0 word stream fed in byte chunks of any size.

    Args:
        width, height: sensor geometry (kept for the caller's validation).
        t0: µs added to every timestamp (faery's ``% t0`` header; 0 for Prophesee files).
    """

    #: bytes a word; :class:`evpr.events.readers.evt21.Evt21Decoder` reads 64-bit words
    WORD_BYTES = 4
    NAME = "EVT 2.0"

    def __init__(self, width: int, height: int, t0: int = 0) -> None:
        self.width, self.height, self.t0 = int(width), int(height), int(t0)
        self._carry = b""
        self._raw_high: int | None = None
        self._overflows = 0
        self._high = -1  # unwrapped time-high (units of 64 µs); -1 before the first
        self._t = 0
        self.triggers: list[np.ndarray] = []
        self.dropped_untimed = 0

    def _words(self, data: bytes) -> np.ndarray:
        """The whole words of the carried bytes + ``data`` (uint32 or uint64); keeps the rest."""
        buf = self._carry + bytes(data) if self._carry else data
        n = len(buf) // self.WORD_BYTES
        self._carry = bytes(buf[self.WORD_BYTES * n :])
        return np.frombuffer(buf, dtype=f"<u{self.WORD_BYTES}", count=n)

    def _timed(self, field: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Times of the words whose 32-bit ``field`` (uint32: type in bits 31..28, the layout
        above; EVT 2.1's upper half) is a CD or trigger word; records the triggers, carries
        the state.

        Returns:
            ``(timed, t, cd, untimed_cd)``: indices of the timed words, their times (µs,
            before ``t0``), and which of them are CD words with a time / without one.
        """
        typ = field >> 28
        hi_pos = np.flatnonzero(typ == 0x8)
        hi_raw = (field[hi_pos] & 0x0FFFFFFF).astype(np.int64)
        hi_full = unwrap(hi_raw, self._raw_high, self._overflows, _PERIOD) * _PERIOD + hi_raw
        timed = np.flatnonzero((typ <= 0x1) | (typ == 0xA))
        hk = last_before(hi_pos, timed)
        high = np.where(hk >= 0, hi_full[np.maximum(hk, 0)] if hi_pos.size else 0, self._high)
        has_time = high >= 0
        tw = field[timed]
        t = running_max(high * 64 + ((tw >> 22) & 0x3F).astype(np.int64), self._t)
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
            tr["id"] = (tw[trig] >> 8) & 0x1F
            tr["value"] = tw[trig] & 1
            self.triggers.append(tr)
        return timed, t, is_cd & has_time, is_cd & ~has_time

    def decode(self, data: bytes) -> np.ndarray:
        """Decode the next bytes; returns canonical CD events (not validated)."""
        w = self._words(data)
        if w.size == 0:
            return np.empty(0, dtype=EVENT_DTYPE)
        timed, t, keep, untimed = self._timed(w)
        self.dropped_untimed += int(untimed.sum())
        cw = w[timed][keep]
        out = np.empty(cw.size, dtype=EVENT_DTYPE)
        out["x"] = (cw >> 11) & 0x7FF
        out["y"] = cw & 0x7FF
        out["t"] = t[keep] + self.t0
        out["p"] = (cw >> 28) & 1
        return out

    def finish(self) -> None:
        """Raise :class:`EventFormatError` if the stream ended inside a word."""
        if self._carry:
            raise EventFormatError(
                f"truncated {self.NAME} stream: it ends with {len(self._carry)} byte(s) of a "
                f"{8 * self.WORD_BYTES}-bit word"
            )

    def trigger_array(self) -> np.ndarray:
        """All trigger events decoded so far, :data:`TRIGGER_DTYPE`."""
        if not self.triggers:
            return np.empty(0, dtype=TRIGGER_DTYPE)
        return np.concatenate(self.triggers)


def encode_evt2_words(events: np.ndarray) -> tuple[np.ndarray, int]:
    """EVT 2.0 words for sorted canonical events; returns ``(words uint32, t0)``.

    ``t0`` (a multiple of 2**34 µs) is the origin to write in a ``% t0`` header line.
    """
    if events.size == 0:
        return np.empty(0, dtype="<u4"), 0
    t = events["t"].astype(np.int64)
    if np.any(np.diff(t) < 0):
        raise EventFormatError("EVT 2.0 encoding needs events sorted by t")
    t0 = int(t[0] >> 34) << 34
    t = t - t0
    high = t >> 6
    prev = np.concatenate(([high[0] - 1], high[:-1]))
    changed = high != prev
    owner, hval = steps(prev, high, changed, 1 << 26)
    n_hi = np.bincount(owner, minlength=t.size)
    counts = n_hi + 1
    start = np.cumsum(counts) - counts
    out = np.empty(int(counts.sum()), dtype="<u4")
    k = np.arange(owner.size) - (np.cumsum(n_hi) - n_hi)[owner]
    out[start[owner] + k] = (0x8 << 28) | (hval & 0x0FFFFFFF)
    on = (events["p"] > 0).astype(np.int64)
    x = events["x"].astype(np.int64)
    y = events["y"].astype(np.int64)
    out[start + n_hi] = (on << 28) | ((t & 0x3F) << 22) | (x << 11) | y
    return out, t0


def encode_evt2(events: np.ndarray, width: int, height: int, *, header: bool = True) -> bytes:
    """A RAW EVT 2.0 byte string (with a ``%`` header giving geometry and ``t0`` by default)."""
    words, t0 = encode_evt2_words(events)
    head = b""
    if header:
        head = (
            f"% evt 2.0\n% format EVT2;width={width};height={height}\n"
            f"% geometry {width}x{height}\n% t0 {t0}\n% end\n"
        ).encode()
    return head + words.tobytes()
