"""Prophesee EVT 3.0: a stateful, vectorised numpy decoder and a simple encoder.

EVT 3.0 is a stream of 16-bit little-endian words; the top 4 bits give the type:

====  ===============  =========================================================
type  name             payload
====  ===============  =========================================================
0x0   EVT_ADDR_Y       bits 10..0 y (bit 11: system type); sets the current row
0x2   EVT_ADDR_X       bit 11 polarity, bits 10..0 x: one CD event at (x, y, t)
0x3   VECT_BASE_X      bit 11 polarity, bits 10..0 x: base of the next vectors
0x4   VECT_12          bits 11..0: events at base_x + i for each set bit i; base_x += 12
0x5   VECT_8           bits 7..0: same with 8 bits; base_x += 8
0x6   EVT_TIME_LOW     bits 11..0: time bits 11..0 (µs)
0x8   EVT_TIME_HIGH    bits 11..0: time bits 23..12 (resets TIME_LOW to 0)
0xA   EXT_TRIGGER      bits 11..8 trigger id, bit 0 edge value (not a CD event)
0xE   OTHERS, 0x7 / 0xF CONTINUED_4 / CONTINUED_12: ignored
====  ===============  =========================================================

Time is 24 bits and wraps every 2**24 µs (16.8 s): a TIME_HIGH that drops by more than half
its range counts one wrap, smaller drops are jitter (time is kept non-decreasing, as
Prophesee's and faery's decoders do). CD words before the first TIME_HIGH have no time and
are dropped. All state (time, overflow count, row, vector base, polarity, half a word) is
carried across chunks, so feeding a file or a ROS packet stream chunk by chunk gives the
same events as decoding it whole.
"""

from __future__ import annotations

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._evtcommon import (
    TRIGGER_DTYPE,
    last_before,
    running_max,
    steps,
    unwrap,
)
from evpr.events.types import EVENT_DTYPE

_POPCOUNT12 = np.array([bin(i).count("1") for i in range(4096)], dtype=np.int64)
_BITS12 = np.arange(12, dtype=np.uint16)


class Evt3Decoder:
    """Decode an EVT 3.0 word stream fed in byte chunks of any size.

    Args:
        width, height: sensor geometry; vector bits past ``width`` are dropped (as faery does).
        t0: µs added to every timestamp (faery's ``% t0`` header; 0 for Prophesee files).

    Attributes:
        triggers: list of :data:`TRIGGER_DTYPE` arrays, one per chunk that had any.
        dropped_untimed: CD events seen before the first TIME_HIGH (dropped).
    """

    def __init__(self, width: int, height: int, t0: int = 0) -> None:
        self.width, self.height, self.t0 = int(width), int(height), int(t0)
        self._carry = b""
        self._msb: int | None = None  # last raw TIME_HIGH value, None before the first
        self._overflows = 0
        self._high = -1  # unwrapped time-high (units of 4096 µs); -1 before the first
        self._low = 0
        self._t = 0
        self._y = 0
        self._base_x = 0
        self._pol = 0
        self.triggers: list[np.ndarray] = []
        self.dropped_untimed = 0

    def decode(self, data: bytes) -> np.ndarray:
        """Decode the next bytes; returns canonical CD events (not validated)."""
        buf = self._carry + bytes(data) if self._carry else data
        n = len(buf) // 2
        self._carry = bytes(buf[2 * n :])
        if n == 0:
            return np.empty(0, dtype=EVENT_DTYPE)
        w = np.frombuffer(buf, dtype="<u2", count=n)
        typ = w >> 12
        payload = (w & 0xFFF).astype(np.int64)

        # --- time at every timed word (CD words and triggers) ---
        hi_pos = np.flatnonzero(typ == 0x8)
        hi_raw = payload[hi_pos]
        hi_full = (unwrap(hi_raw, self._msb, self._overflows, 4096) << 12) | hi_raw
        lo_pos = np.flatnonzero(typ == 0x6)
        ev_mask = (typ == 0x2) | (typ == 0x4) | (typ == 0x5)
        timed = np.flatnonzero(ev_mask | (typ == 0xA))
        hk = last_before(hi_pos, timed)
        lk = last_before(lo_pos, timed)
        high = np.where(hk >= 0, hi_full[np.maximum(hk, 0)] if hi_pos.size else 0, self._high)
        last_hi_at = np.where(hk >= 0, hi_pos[np.maximum(hk, 0)] if hi_pos.size else 0, -1)
        lo_ok = (lk >= 0) & ((lo_pos[np.maximum(lk, 0)] if lo_pos.size else 0) > last_hi_at)
        low = np.where(lo_ok, payload[lo_pos[np.maximum(lk, 0)]] if lo_pos.size else 0, 0)
        low = np.where(~lo_ok & (hk < 0), self._low, low)
        has_time = high >= 0
        t = running_max((high << 12) | low, self._t)
        t = np.where(has_time, t, 0)

        # --- state at the end of the chunk ---
        if hi_pos.size:
            self._msb = int(hi_raw[-1])
            self._overflows = int(hi_full[-1] >> 12)
            self._high = int(hi_full[-1])
            self._low = 0
        if lo_pos.size and (not hi_pos.size or lo_pos[-1] > hi_pos[-1]):
            self._low = int(payload[lo_pos[-1]])
        if t.size and has_time.any():
            self._t = int(t[has_time][-1])

        is_ev = ev_mask[timed]
        self._collect_triggers(w[timed[~is_ev]], t[~is_ev], has_time[~is_ev])
        return self._events(w, typ, payload, timed[is_ev], t[is_ev], has_time[is_ev])

    def _events(self, w, typ, payload, pos, t, has_time) -> np.ndarray:
        """CD events of the words at ``pos`` (sorted word indices) with their times ``t``."""
        # row: the last EVT_ADDR_Y before each word
        y_pos = np.flatnonzero(typ == 0x0)
        yk = last_before(y_pos, pos)
        y = np.where(
            yk >= 0, (payload[y_pos[np.maximum(yk, 0)]] if y_pos.size else 0) & 0x7FF, self._y
        )
        if y_pos.size:
            self._y = int(payload[y_pos[-1]] & 0x7FF)

        # vector base x and polarity: last VECT_BASE_X plus 12 / 8 per vector word since
        b_pos = np.flatnonzero(typ == 0x3)
        v_pos = np.flatnonzero((typ == 0x4) | (typ == 0x5))
        v_cum = np.zeros(v_pos.size + 1, dtype=np.int64)
        np.cumsum(np.where(typ[v_pos] == 0x4, 12, 8), out=v_cum[1:])
        b_x = payload[b_pos] & 0x7FF
        b_pol = (payload[b_pos] >> 11) & 1
        b_cum = v_cum[np.searchsorted(v_pos, b_pos)]  # vector increments before each base
        t_typ = typ[pos]
        addr = t_typ == 0x2
        x0 = payload[pos] & 0x7FF
        pol = (payload[pos] >> 11) & 1
        bits = np.ones(pos.size, dtype=np.int64)
        vec = ~addr
        if vec.any():
            vp = pos[vec]
            vj = np.searchsorted(v_pos, vp)  # index of each vector word among vector words
            bk = last_before(b_pos, vp)
            okb = bk >= 0
            bkc = np.maximum(bk, 0)
            base = (
                np.where(
                    okb,
                    (b_x[bkc] - b_cum[bkc]) if b_pos.size else 0,
                    self._base_x,
                )
                + v_cum[vj]
            )
            x0[vec] = base
            pol[vec] = np.where(okb, b_pol[bkc] if b_pos.size else 0, self._pol)
            bits[vec] = np.where(t_typ[vec] == 0x4, payload[vp], payload[vp] & 0xFF)
        if b_pos.size:
            self._base_x = int(b_x[-1] - b_cum[-1] + v_cum[-1])
            self._pol = int(b_pol[-1])
        else:
            self._base_x += int(v_cum[-1])

        keep = has_time
        self.dropped_untimed += int(np.sum(_POPCOUNT12[bits[~keep]]))
        if not keep.all():
            x0, y, t, pol, bits, addr = (a[keep] for a in (x0, y, t, pol, bits, addr))
        if addr.all():
            row, col = np.arange(x0.size), np.zeros(x0.size, dtype=np.int64)
        else:
            mat = ((bits[:, None].astype(np.uint16) >> _BITS12) & 1).astype(bool)
            row, col = np.nonzero(mat)
        x = x0[row] + col
        inside = addr[row] | (x < self.width)
        if not inside.all():
            row, x = row[inside], x[inside]
        out = np.empty(row.size, dtype=EVENT_DTYPE)
        out["x"] = np.minimum(x, 0xFFFF)
        out["y"] = y[row]
        out["t"] = t[row] + self.t0
        out["p"] = pol[row]
        return out

    def _collect_triggers(self, words, t, has_time) -> None:
        if words.size == 0:
            return
        tr = np.empty(int(has_time.sum()), dtype=TRIGGER_DTYPE)
        tr["t"] = t[has_time] + self.t0
        tr["id"] = (words[has_time] >> 8) & 0xF
        tr["value"] = words[has_time] & 1
        self.triggers.append(tr)

    def finish(self) -> None:
        """Raise :class:`EventFormatError` if the stream ended inside a 16-bit word."""
        if self._carry:
            raise EventFormatError("truncated EVT 3.0 stream: it ends with half a 16-bit word")

    def trigger_array(self) -> np.ndarray:
        """All trigger events decoded so far, :data:`TRIGGER_DTYPE`."""
        if not self.triggers:
            return np.empty(0, dtype=TRIGGER_DTYPE)
        return np.concatenate(self.triggers)


def encode_evt3_words(events: np.ndarray) -> tuple[np.ndarray, int]:
    """EVT 3.0 words for sorted canonical events (no vectors: one EVT_ADDR_X per event).

    Returns ``(words uint16, t0)``: ``t0`` is the µs origin to put in a ``% t0`` header line
    (a multiple of 2**24) so that a decoder restores absolute timestamps.
    """
    if events.size == 0:
        return np.empty(0, dtype="<u2"), 0
    t = events["t"].astype(np.int64)
    if np.any(np.diff(t) < 0):
        raise EventFormatError("EVT 3.0 encoding needs events sorted by t")
    t0 = int(t[0] >> 24) << 24
    t = t - t0
    high = t >> 12
    prev_high = np.concatenate(([high[0] - 1], high[:-1]))
    new_high = high != prev_high
    prev_t = np.concatenate(([-1], t[:-1]))
    new_low = (t != prev_t) | new_high
    y = events["y"].astype(np.int64)
    new_y = np.concatenate(([True], y[1:] != y[:-1])) | new_high
    owner, hval = steps(prev_high, high, new_high, 1024)
    n_hi = np.bincount(owner, minlength=t.size)
    counts = n_hi + new_low + new_y + 1
    start = np.cumsum(counts) - counts
    out = np.empty(int(counts.sum()), dtype="<u2")
    k = np.arange(owner.size) - (np.cumsum(n_hi) - n_hi)[owner]
    out[start[owner] + k] = 0x8000 | (hval & 0xFFF)
    pos = start + n_hi
    out[pos[new_low]] = 0x6000 | (t[new_low] & 0xFFF)
    pos = pos + new_low
    out[pos[new_y]] = y[new_y] & 0x7FF
    pos = pos + new_y
    on = (events["p"] > 0).astype(np.int64)
    out[pos] = 0x2000 | (on << 11) | events["x"].astype(np.int64)
    return out, t0


def encode_evt3(events: np.ndarray, width: int, height: int, *, header: bool = True) -> bytes:
    """A RAW EVT 3.0 byte string (with a ``%`` header giving geometry and ``t0`` by default)."""
    words, t0 = encode_evt3_words(events)
    head = b""
    if header:
        head = (
            f"% evt 3.0\n% format EVT3;width={width};height={height}\n"
            f"% geometry {width}x{height}\n% t0 {t0}\n% end\n"
        ).encode()
    return head + words.tobytes()
