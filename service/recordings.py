"""Event sources the web viewer localises from: uploaded recordings and the samples of a dataset.

An uploaded recording (any format :func:`evpr.events.readers.read_events` reads) is decoded
once and kept in memory in a small LRU store (:class:`RecordingStore`), so that choosing another
window costs no second upload. A dataset (``evpr serve --dataset DIR``) gives its test samples
with their ground-truth positions. Both hand out windows as packed 13-byte event records
(``application/octet-stream``), which the viewer posts to ``/localize`` like any client.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.atomic import atomic_open, atomic_write_json
from evpr.core.errors import EvprError
from evpr.events.types import EventStream

log = logging.getLogger(__name__)

_SAFE_SUFFIX = set("abcdefghijklmnopqrstuvwxyz0123456789.")


@dataclass
class Recording:
    """A decoded upload: its events and what the viewer shows of it."""

    id: str
    name: str
    format: str
    stream: EventStream
    created: float

    def info(self) -> dict[str, Any]:
        s = self.stream
        n = len(s.events)
        return {
            "id": self.id,
            "name": self.name,
            "format": self.format,
            "width": s.width,
            "height": s.height,
            "events": n,
            "t_first_us": int(s.events["t"][0]) if n else None,
            "t_last_us": int(s.events["t"][-1]) if n else None,
        }


def _suffix(name: str) -> str:
    """The file name's extension(s) if harmless (format detection looks at them), else none."""
    suffix = "".join(Path(name).suffixes[-2:]).lower()
    return suffix if suffix and set(suffix) <= _SAFE_SUFFIX and len(suffix) <= 16 else ""


def decode_upload(name: str, data: bytes, sensor: tuple[int, int] | None = None) -> Recording:
    """A new :class:`Recording` of an uploaded file's bytes (``name``: its file name).

    Raises:
        EvprError: the readers cannot decode it (the message names the problem).
    """
    from evpr.events.readers import read_events

    with tempfile.TemporaryDirectory(prefix="evpr-upload-") as tmp:
        path = Path(tmp) / f"recording{_suffix(name)}"
        path.write_bytes(data)
        stream, fmt = read_events(path, sensor=sensor)
    if len(stream.events) == 0:
        raise EvprError(f"{name}: the recording holds no events")
    return Recording(secrets.token_hex(8), Path(name).name[:200], fmt, stream, time.time())


class RecordingStore:
    """At most ``capacity`` decoded recordings, least recently used evicted first."""

    def __init__(self, capacity: int = 4) -> None:
        self.capacity = capacity
        self._items: OrderedDict[str, Recording] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, name: str, data: bytes, sensor: tuple[int, int] | None = None) -> Recording:
        """Decode ``data`` (the file's bytes; ``name`` its file name) and keep it.

        Raises:
            EvprError: the readers cannot decode it (the message names the problem).
        """
        rec = decode_upload(name, data, sensor)
        with self._lock:
            self._items[rec.id] = rec
            while len(self._items) > self.capacity:
                old, _ = self._items.popitem(last=False)
                log.info("recording %s evicted (store holds %d)", old, self.capacity)
        return rec

    def get(self, rec_id: str) -> Recording | None:
        with self._lock:
            rec = self._items.get(rec_id)
            if rec is not None:
                self._items.move_to_end(rec_id)
            return rec

    def __len__(self) -> int:
        return len(self._items)


class SharedRecordingStore:
    """The same store in a directory shared by the service's processes (``--processes N``):
    a recording is its events as ``<id>.npy`` (memory-mapped when read) beside ``<id>.json``,
    both written atomically; the least recently used (file time) beyond ``capacity`` go."""

    def __init__(self, directory: Path, capacity: int = 4) -> None:
        self.capacity = capacity
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)

    def add(self, name: str, data: bytes, sensor: tuple[int, int] | None = None) -> Recording:
        rec = decode_upload(name, data, sensor)
        with atomic_open(self.dir / f"{rec.id}.npy") as f:
            np.save(f, rec.stream.events)
        meta = {"name": rec.name, "format": rec.format, "created": rec.created}
        meta.update(width=rec.stream.width, height=rec.stream.height)
        atomic_write_json(self.dir / f"{rec.id}.json", meta)
        kept = sorted(self.dir.glob("*.json"), key=lambda f: f.stat().st_mtime, reverse=True)
        for old in kept[self.capacity :]:
            old.unlink(missing_ok=True)
            old.with_suffix(".npy").unlink(missing_ok=True)
            log.info("recording %s evicted (store holds %d)", old.stem, self.capacity)
        return rec

    def get(self, rec_id: str) -> Recording | None:
        if not rec_id.isalnum():
            return None
        meta_file = self.dir / f"{rec_id}.json"
        try:
            meta = json.loads(meta_file.read_text())
            events = np.load(self.dir / f"{rec_id}.npy", mmap_mode="r")
            os.utime(meta_file)  # most recently used
        except (OSError, ValueError):
            return None
        stream = EventStream(events, int(meta["width"]), int(meta["height"]))
        return Recording(rec_id, meta["name"], meta["format"], stream, float(meta["created"]))

    def __len__(self) -> int:
        return len(list(self.dir.glob("*.json")))


def packed_window(stream: EventStream, t_end_us: int | None, window_us: int) -> tuple[bytes, dict]:
    """The events of ``[t_end - window, t_end)`` as packed records, and their description
    (``width``, ``height``, ``t_start_us``, ``t_end_us``, ``events``).

    ``t_end_us`` None: the recording's last event (windows are ``(t_end - window, t_end]``).
    """
    ev = stream.events
    end = int(ev["t"][-1]) if t_end_us is None else int(t_end_us)
    win = stream.window(end - window_us, end).events
    meta = {
        "width": stream.width,
        "height": stream.height,
        "t_start_us": end - window_us,
        "t_end_us": end,
        "events": int(len(win)),
    }
    return np.ascontiguousarray(win).tobytes(), meta


class DatasetSamples:
    """The test samples of a dataset, with ground truth, for the viewer (``--dataset DIR``)."""

    def __init__(self, root: Path, split: str = "test") -> None:
        from evpr.datasets.format import Dataset

        self.root = Path(root)
        self.dataset = Dataset.open(self.root)
        self.split = split
        self._archives: dict[str, Any] = {}
        self._lock = threading.Lock()

    def list(self) -> list[dict[str, Any]]:
        out = []
        for trav in self.dataset.traverses:
            for i, s in enumerate(self.dataset.samples(trav, split=self.split)):
                out.append(
                    {"traverse": trav, "index": i, "t_us": int(s.t_us), "lat": s.lat, "lon": s.lon}
                )
        return out

    def window(self, traverse: str, index: int, window_us: int) -> tuple[bytes, dict]:
        """The sample's event window (ending at its timestamp) as packed records + description.

        Raises:
            KeyError: no such traverse or sample.
        """
        if traverse not in self.dataset.traverses:
            raise KeyError(f"no traverse {traverse!r} (have {', '.join(self.dataset.traverses)})")
        samples = self.dataset.samples(traverse, split=self.split)
        if not 0 <= index < len(samples):
            raise KeyError(f"traverse {traverse!r} has {len(samples)} {self.split} samples")
        s = samples[index]
        with self._lock:
            arch = self._archives.get(traverse) or self.dataset.events(traverse)
            self._archives[traverse] = arch
            stream = arch.event_window(s.t_us, window_us)
        body = np.ascontiguousarray(stream.events).tobytes()
        meta = {
            "width": stream.width,
            "height": stream.height,
            "t_start_us": int(s.t_us) - window_us,
            "t_end_us": int(s.t_us),
            "events": int(len(stream.events)),
            "lat": s.lat,
            "lon": s.lon,
        }
        return body, meta
