"""Cut a stream of event chunks into consecutive fixed time windows, without loading it all."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from evpr.core.errors import EvprError
from evpr.events.readers._common import concat


def window_bounds(
    chunks: Iterable[np.ndarray], window_us: int, t_start_us: int | None = None
) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield ``(t_start, t_end, events)`` for windows ``t_start <= t < t_end``.

    Args:
        chunks: sorted canonical event arrays, in time order (e.g. a reader's chunks).
        window_us: window length in µs (> 0).
        t_start_us: start of the first window; default the first event's t. Earlier events
            are skipped.

    Yields:
        Every window from the first one up to the one holding the last event, empty ones
        included, so that window k starts at ``t_start + k * window_us``. Memory holds at
        most one chunk plus one window.
    """
    window_us = int(window_us)
    if window_us <= 0:
        raise EvprError(f"window length must be positive, got {window_us} us")
    start = t_start_us
    pending: list[np.ndarray] = []
    for chunk in chunks:
        if chunk.size == 0:
            continue
        if start is None:
            start = int(chunk["t"][0])
        pending.append(chunk)
        if int(chunk["t"][-1]) < start + window_us:
            continue
        buf = concat(pending)
        t = np.ascontiguousarray(buf["t"])  # searchsorted would copy a strided field each call
        lo = int(np.searchsorted(t, start, side="left"))
        while int(t[-1]) >= start + window_us:
            hi = int(np.searchsorted(t, start + window_us, side="left"))
            yield start, start + window_us, buf[lo:hi]
            lo = hi
            start += window_us
        pending = [buf[lo:]]
    if start is None:
        return
    buf = concat(pending)
    if buf.size:
        lo = int(np.searchsorted(buf["t"], start, side="left"))
        if lo < buf.size:
            yield start, start + window_us, buf[lo:]


def window_of(chunks: Iterable[np.ndarray], t_start_us: int, t_end_us: int) -> np.ndarray:
    """The events with ``t_start_us < t <= t_end_us`` of sorted chunks, reading no further
    than the first chunk past ``t_end_us``: memory holds one chunk plus the window."""
    keep: list[np.ndarray] = []
    for chunk in chunks:
        if chunk.size == 0:
            continue
        t = chunk["t"]
        if int(t[-1]) > t_start_us:
            lo = int(np.searchsorted(t, t_start_us, side="right"))
            hi = int(np.searchsorted(t, t_end_us, side="right"))
            if hi > lo:
                keep.append(chunk[lo:hi].copy())  # a copy: the chunk itself is freed
        if int(t[-1]) > t_end_us:
            break
    return concat(keep)


def last_window(chunks: Iterable[np.ndarray], window_us: int) -> tuple[np.ndarray, int | None]:
    """``(events, t_last)``: the events within ``window_us`` of the last one (``t_last -
    window_us < t <= t_last``), keeping a rolling buffer: memory holds one chunk plus the
    window. ``t_last`` is None for no events."""
    t_last = None
    parts: list[np.ndarray] = []
    for chunk in chunks:
        if chunk.size == 0:
            continue
        t_last = int(chunk["t"][-1])
        parts.append(chunk)
        # drop what is older than the window of the newest event
        while len(parts) > 1 and int(parts[0]["t"][-1]) <= t_last - window_us:
            parts.pop(0)
        if len(parts) > 2:
            buf = concat(parts)
            parts = [buf[int(np.searchsorted(buf["t"], t_last - window_us, side="right")) :].copy()]
    if t_last is None:
        return concat([]), None
    buf = concat(parts)
    lo = int(np.searchsorted(buf["t"], t_last - window_us, side="right"))
    return buf[lo:].copy(), t_last


def sliding_windows(
    chunks: Iterable[np.ndarray], every_us: int, window_us: int, first_end_us: int | None = None
) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_end, events)`` for windows ``t_end - window_us < t <= t_end`` at ``t_end =
    first_end + k * every_us`` up to the last event (default first end: the first event +
    ``window_us``). Memory holds one chunk plus a window."""
    every_us, window_us = int(every_us), int(window_us)
    if every_us <= 0 or window_us <= 0:
        raise EvprError("window length and step must be positive")
    end = first_end_us
    pending: list[np.ndarray] = []
    last_t = None
    for chunk in chunks:
        if chunk.size == 0:
            continue
        if end is None:
            end = int(chunk["t"][0]) + window_us
        last_t = int(chunk["t"][-1])
        pending.append(chunk)
        if last_t <= end:
            continue
        buf = concat(pending)
        t = np.ascontiguousarray(buf["t"])
        while int(t[-1]) > end:
            lo = int(np.searchsorted(t, end - window_us, side="right"))
            hi = int(np.searchsorted(t, end, side="right"))
            yield end, buf[lo:hi]
            end += every_us
        cut = int(np.searchsorted(t, end - window_us, side="right"))
        pending = [buf[cut:].copy()]
    if end is None or last_t is None:
        return
    buf = concat(pending)
    while end <= last_t:
        t = buf["t"]
        lo = int(np.searchsorted(t, end - window_us, side="right"))
        hi = int(np.searchsorted(t, end, side="right"))
        yield end, buf[lo:hi]
        end += every_us
