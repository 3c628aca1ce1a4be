"""A traverse's event stream in HDF5: a streaming writer and a lazy, windowed reader.

``events.h5`` holds four 1-D datasets of equal length N, ``x`` (uint16), ``y`` (uint16),
``t`` (int64, microseconds, non-decreasing) and ``p`` (uint8, 1 = ON), chunked by
:data:`BLOCK_EVENTS` events and compressed (gzip level 1 + shuffle, readable by any HDF5 tool),
plus ``t_index`` (int64, ceil(N / BLOCK_EVENTS)): the timestamp of the first event of every
block, so that a window is found by reading only the blocks it touches. Root attributes:
``width``, ``height`` (sensor, pixels), ``block_events``, ``format``.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np

from evpr.core.errors import DatasetError, EventValidationError
from evpr.events.types import EVENT_DTYPE, EventStream

BLOCK_EVENTS = 1 << 16  # events per HDF5 chunk and per t_index entry
ARCHIVE_FORMAT = "evpr-events/1"
_FIELDS = ("x", "y", "t", "p")
_COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


class EventArchiveWriter:
    """Streams sorted event chunks into ``events.h5`` with bounded memory (one block buffered)."""

    def __init__(self, path: Path, width: int, height: int):
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self._f = h5py.File(self.path, "w")
        self._f.attrs.update(
            {
                "width": self.width,
                "height": self.height,
                "block_events": BLOCK_EVENTS,
                "format": ARCHIVE_FORMAT,
            }
        )
        for name in _FIELDS:
            self._f.create_dataset(
                name,
                shape=(0,),
                maxshape=(None,),
                dtype=EVENT_DTYPE[name],
                chunks=(BLOCK_EVENTS,),
                **_COMPRESSION,
            )
        self._buf: list[np.ndarray] = []
        self._buffered = 0
        self.n_events = 0  # appended so far (written + buffered)
        self._written = 0
        self.t_first_us: int | None = None
        self.t_last_us: int | None = None
        self._t_index: list[int] = []

    def append(self, events: np.ndarray) -> None:
        """Append canonical events: in the sensor, sorted, none earlier than the last appended."""
        if events.dtype != EVENT_DTYPE:
            if events.dtype.names is None or not set(_FIELDS) <= set(events.dtype.names):
                raise EventValidationError(
                    f"{self.path}: events need fields x, y, t, p; got {events.dtype}"
                )
            conv = np.empty(len(events), EVENT_DTYPE)
            for k in _FIELDS:
                conv[k] = events[k]
            events = conv
        if len(events) == 0:
            return
        t = events["t"]
        if self.t_last_us is not None and int(t[0]) < self.t_last_us:
            raise EventValidationError(
                f"{self.path}: appended events start at {int(t[0])} us, before the last event "
                f"already written ({self.t_last_us} us)"
            )
        if len(t) > 1 and bool(np.any(t[1:] < t[:-1])):
            i = int(np.flatnonzero(t[1:] < t[:-1])[0]) + 1
            raise EventValidationError(f"{self.path}: appended events unsorted at index {i}")
        if int(events["x"].max()) >= self.width or int(events["y"].max()) >= self.height:
            raise EventValidationError(
                f"{self.path}: events outside the {self.width}x{self.height} sensor "
                f"(max x={int(events['x'].max())}, y={int(events['y'].max())})"
            )
        if self.t_first_us is None:
            self.t_first_us = int(t[0])
        self.t_last_us = int(t[-1])
        self._buf.append(events)
        self._buffered += len(events)
        self.n_events += len(events)
        if self._buffered >= BLOCK_EVENTS:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if not self._buffered:
            return
        data = np.concatenate(self._buf) if len(self._buf) > 1 else self._buf[0]
        n = len(data) if final else (len(data) // BLOCK_EVENTS) * BLOCK_EVENTS
        head, rest = data[:n], data[n:]
        start = self._written
        for name in _FIELDS:
            ds = self._f[name]
            ds.resize((start + n,))
            ds[start:] = head[name]
        self._t_index.extend(int(v) for v in head["t"][::BLOCK_EVENTS])
        self._written += n
        self._buf = [rest] if len(rest) else []
        self._buffered = len(rest)

    def close(self) -> None:
        """Write the remaining events and the block index; close the file."""
        if self._f is None:
            return
        self._flush(final=True)
        self._f.create_dataset("t_index", data=np.asarray(self._t_index, dtype=np.int64))
        self._f.close()
        self._f = None

    def abort(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


class EventArchive:
    """Lazy reader of ``events.h5``: windows are read block by block, never the whole stream.

    Safe to pickle and to use after ``fork`` (e.g. in DataLoader workers): the HDF5 file is
    (re)opened in each process on first use.
    """

    def __init__(self, path: str | os.PathLike, width: int, height: int, cache_blocks: int = 8):
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self._cache_blocks = cache_blocks
        self._f: h5py.File | None = None
        self._pid = -1
        self._index: np.ndarray | None = None
        self._n = 0
        self._block = BLOCK_EVENTS
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def __getstate__(self) -> dict:
        return {
            "path": self.path,
            "width": self.width,
            "height": self.height,
            "cache_blocks": self._cache_blocks,
        }

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["width"], state["height"], state["cache_blocks"])

    def _file(self) -> h5py.File:
        if self._f is None or self._pid != os.getpid():
            try:
                f = h5py.File(self.path, "r")
            except FileNotFoundError:
                raise DatasetError(f"{self.path}: missing") from None
            except OSError as exc:
                raise DatasetError(f"{self.path}: not a readable HDF5 file ({exc})") from None
            missing = [k for k in _FIELDS if k not in f]
            if missing:
                f.close()
                raise DatasetError(f"{self.path}: missing HDF5 dataset(s) {', '.join(missing)}")
            lengths = {k: f[k].shape[0] for k in _FIELDS}
            if len(set(lengths.values())) != 1:
                f.close()
                raise DatasetError(f"{self.path}: x, y, t, p differ in length: {lengths}")
            self._f, self._pid, self._n = f, os.getpid(), lengths["t"]
            self._cache.clear()
            self._block = int(f.attrs.get("block_events", BLOCK_EVENTS))
            if "t_index" in f and f["t_index"].shape[0] == -(-self._n // self._block):
                self._index = f["t_index"][:]
            else:  # a foreign file without the index: build it once, block by block
                t = f["t"]
                self._index = np.array(
                    [t[i] for i in range(0, self._n, self._block)], dtype=np.int64
                )
        return self._f

    def close(self) -> None:
        if self._f is not None and self._pid == os.getpid():
            self._f.close()
        self._f = None

    def __enter__(self) -> EventArchive:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        self._file()
        return self._n

    @property
    def t_first_us(self) -> int | None:
        return int(self._t_block(0)[0]) if len(self) else None

    @property
    def t_last_us(self) -> int | None:
        n = len(self)
        return int(self._t_block((n - 1) // self._block)[-1]) if n else None

    def _t_block(self, b: int) -> np.ndarray:
        f = self._file()
        if b in self._cache:
            self._cache.move_to_end(b)
            return self._cache[b]
        t = f["t"][b * self._block : (b + 1) * self._block]
        self._cache[b] = t
        if len(self._cache) > self._cache_blocks:
            self._cache.popitem(last=False)
        return t

    def searchsorted(self, t_us, side: str = "right") -> np.ndarray | int:
        """Indices as ``np.searchsorted(t, t_us, side)`` over the whole stream, reading few blocks."""
        self._file()
        q = np.atleast_1d(np.asarray(t_us, dtype=np.int64))
        out = np.empty(len(q), dtype=np.int64)
        idx = self._index
        if self._n == 0:
            out[:] = 0
        else:
            if side == "right":
                blocks = np.searchsorted(idx, q, side="right") - 1
            else:
                blocks = np.searchsorted(idx, q, side="left") - 1
            for b in np.unique(blocks):
                sel = blocks == b
                if b < 0:
                    out[sel] = 0
                    continue
                tb = self._t_block(int(b))
                out[sel] = b * self._block + np.searchsorted(tb, q[sel], side=side)
        return int(out[0]) if np.ndim(t_us) == 0 else out

    def read(self, lo: int, hi: int) -> np.ndarray:
        """Events with index ``lo <= i < hi`` as a canonical structured array."""
        f = self._file()
        lo, hi = max(0, int(lo)), min(self._n, int(hi))
        out = np.empty(max(0, hi - lo), dtype=EVENT_DTYPE)
        if hi > lo:
            for k in _FIELDS:
                out[k] = f[k][lo:hi]
        return out

    def window(self, t_start_us: int, t_end_us: int) -> np.ndarray:
        """Events with ``t_start_us < t <= t_end_us`` (structured array of EVENT_DTYPE)."""
        lo, hi = self.searchsorted(np.array([t_start_us, t_end_us]), side="right")
        return self.read(lo, hi)

    def event_window(self, t_end_us: int, window_us: int = 25_000) -> EventStream:
        """The ``window_us`` of events ending at ``t_end_us`` (the paper's 25 ms query)."""
        return EventStream(
            self.window(int(t_end_us) - int(window_us), int(t_end_us)), self.width, self.height
        )

    def count_windows(self, t_end_us: np.ndarray, window_us: int = 25_000) -> np.ndarray:
        """Number of events in each window ``(t - window_us, t]``; int64 (Q,)."""
        t_end = np.asarray(t_end_us, dtype=np.int64)
        return self.searchsorted(t_end, "right") - self.searchsorted(t_end - window_us, "right")

    def iter_chunks(self, n_events: int = 1 << 20):
        """Iterate over the whole stream in chunks of at most ``n_events`` (bounded memory)."""
        n = len(self)
        for lo in range(0, n, n_events):
            yield self.read(lo, lo + n_events)

    def __repr__(self) -> str:
        return f"EventArchive({str(self.path)!r}, {self.width}x{self.height})"
