"""The on-disk dataset format and its reader (:class:`Dataset`; the streaming writer:
:mod:`evpr.datasets.writer`).

Layout (documented precisely in ``docs/dataset-format.md``)::

    DATASET/dataset.json          name, sensor {width, height}, rgb size, traverses, split, provenance
    DATASET/<traverse>/events.h5  HDF5 datasets x, y, t (us), p (+ t_index): chunked, compressed
    DATASET/<traverse>/frames.csv one row a sample: t_us, lat, lon, rgb, aps, split
    DATASET/<traverse>/rgb/...    consumer-camera images (paths relative to the traverse dir)
    DATASET/<traverse>/aps/...    DAVIS APS frames

A sample is a place visit: its event query is the 25 ms of events ending at ``t_us`` (the
paper's window, Sec. III-A); its images are ``rgb`` (consumer camera) and ``aps`` (DAVIS).
"""

from __future__ import annotations

import csv
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from evpr.core.errors import DatasetError
from evpr.datasets.archive import BLOCK_EVENTS, EventArchive

log = logging.getLogger(__name__)

FORMAT = "evpr-dataset/1"
SPLITS = ("train", "val", "test")
TRAVERSES = ("daytime", "sunset1", "sunset2", "sunrise", "morning", "night")  # Brisbane-Event-VPR
FRAMES_COLUMNS = ("t_us", "lat", "lon", "rgb", "aps", "split")
DEFAULT_WINDOW_US = 25_000  # paper, Sec. III-A: 25 ms of events per query

__all__ = [
    "BLOCK_EVENTS",
    "DEFAULT_WINDOW_US",
    "FORMAT",
    "SPLITS",
    "TRAVERSES",
    "Dataset",
    "EventArchive",
    "Sample",
]


@dataclass(frozen=True)
class Sample:
    """One place visit of one traverse.

    Attributes:
        traverse: traverse name (e.g. ``daytime``).
        index: row number in the traverse's frames.csv (0-based).
        t_us: time of the visit, microseconds, in the event stream's clock; the event query
            is the window ``(t_us - 25 ms, t_us]``.
        lat, lon: WGS84 position in degrees.
        rgb: absolute path of the consumer-camera image, or None.
        aps: absolute path of the DAVIS APS frame, or None.
        split: ``train``, ``val`` or ``test``.
    """

    traverse: str
    index: int
    t_us: int
    lat: float
    lon: float
    rgb: Path | None
    aps: Path | None
    split: str


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing (not a dataset directory)") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable JSON ({exc})") from None


def read_frames_csv(path: Path, traverse: str) -> list[Sample]:
    """Parse one traverse's frames.csv into samples (image paths made absolute)."""
    base = path.parent
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in FRAMES_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise DatasetError(f"{path}: missing column(s) {', '.join(missing)}")
            out = []
            for i, row in enumerate(reader):
                try:
                    t_us, lat, lon = int(row["t_us"]), float(row["lat"]), float(row["lon"])
                except (TypeError, ValueError):
                    raise DatasetError(
                        f"{path}: line {i + 2}: bad t_us/lat/lon "
                        f"{row.get('t_us')!r}, {row.get('lat')!r}, {row.get('lon')!r}"
                    ) from None
                rgb, aps = row["rgb"] or "", row["aps"] or ""
                out.append(
                    Sample(
                        traverse=traverse,
                        index=i,
                        t_us=t_us,
                        lat=lat,
                        lon=lon,
                        rgb=(base / rgb).resolve() if rgb else None,
                        aps=(base / aps).resolve() if aps else None,
                        split=(row["split"] or "").strip(),
                    )
                )
            return out
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None


class Dataset:
    """A dataset directory opened for reading (cheap: files are read when first needed)."""

    def __init__(self, root: Path, meta: dict):
        self.root = root
        self.meta = meta
        self._samples: dict[str, list[Sample]] = {}
        self._archives: dict[str, EventArchive] = {}

    @classmethod
    def open(cls, root: str | os.PathLike) -> Dataset:
        """Open ``root``; raises :class:`DatasetError` when dataset.json is missing or malformed."""
        root = Path(root).resolve()
        if not root.is_dir():
            raise DatasetError(f"{root}: no such dataset directory")
        meta = _read_json(root / "dataset.json")
        for key in ("name", "sensor", "traverses"):
            if key not in meta:
                raise DatasetError(f"{root / 'dataset.json'}: missing key {key!r}")
        try:
            int(meta["sensor"]["width"]), int(meta["sensor"]["height"])
        except (KeyError, TypeError, ValueError):
            raise DatasetError(
                f"{root / 'dataset.json'}: 'sensor' must be {{width, height}}, got {meta['sensor']!r}"
            ) from None
        if not isinstance(meta["traverses"], list):
            raise DatasetError(f"{root / 'dataset.json'}: 'traverses' must be a list of names")
        return cls(root, meta)

    @property
    def name(self) -> str:
        return str(self.meta["name"])

    @property
    def sensor(self) -> tuple[int, int]:
        """Event sensor (width, height) in pixels."""
        return int(self.meta["sensor"]["width"]), int(self.meta["sensor"]["height"])

    @property
    def rgb_size(self) -> tuple[int, int] | None:
        """Consumer-camera image (width, height) in pixels, if recorded in dataset.json."""
        s = self.meta.get("rgb")
        return (int(s["width"]), int(s["height"])) if s else None

    @property
    def traverses(self) -> list[str]:
        return [str(t) for t in self.meta["traverses"]]

    def _check_traverse(self, traverse: str) -> Path:
        if traverse not in self.traverses:
            raise DatasetError(
                f"{self.root}: no traverse {traverse!r} (have: {', '.join(self.traverses)})"
            )
        return self.root / traverse

    def samples(self, traverse: str, split: str | None = None) -> list[Sample]:
        """The samples of ``traverse`` in frames.csv order, optionally only those of ``split``."""
        if traverse not in self._samples:
            d = self._check_traverse(traverse)
            self._samples[traverse] = read_frames_csv(d / "frames.csv", traverse)
        rows = self._samples[traverse]
        if split is None:
            return list(rows)
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r} (expected one of {', '.join(SPLITS)})")
        return [s for s in rows if s.split == split]

    def events(self, traverse: str) -> EventArchive:
        """The traverse's event stream as a lazy HDF5 reader (one per traverse, reused)."""
        if traverse not in self._archives:
            d = self._check_traverse(traverse)
            w, h = self.sensor
            self._archives[traverse] = EventArchive(d / "events.h5", w, h)
        return self._archives[traverse]

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, name={self.name!r}, traverses={self.traverses})"
