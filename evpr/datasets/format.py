"""The on-disk dataset format: reader (:class:`Dataset`) and streaming writer (:class:`DatasetWriter`).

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
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from evpr.core.atomic import replace_dir, tmp_sibling
from evpr.core.errors import DatasetError
from evpr.datasets.archive import BLOCK_EVENTS, EventArchive, EventArchiveWriter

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
    "DatasetWriter",
    "EventArchive",
    "Sample",
    "TraverseWriter",
    "encode_image",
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


def _image_params(ext: str) -> list[int]:
    return [cv2.IMWRITE_JPEG_QUALITY, 95] if ext in (".jpg", ".jpeg") else []


def encode_image(img: np.ndarray, ext: str) -> bytes:
    """The file :class:`TraverseWriter` writes for ``img`` (BGR or grey uint8) in format ``ext``
    (".jpg": JPEG quality 95, ".png"), as bytes: the same bytes as its ``cv2.imwrite``."""
    ok, buf = cv2.imencode(ext, np.asarray(img), _image_params(ext))
    if not ok:
        raise DatasetError(f"could not encode a {ext} image")
    return buf.tobytes()


class TraverseWriter:
    """Writes one traverse: events (streamed into HDF5), samples and their images."""

    def __init__(self, directory: Path, name: str, sensor: tuple[int, int], exts: tuple[str, str]):
        self.directory = directory
        self.name = name
        self.width, self.height = sensor
        self._rgb_ext, self._aps_ext = exts
        directory.mkdir(parents=True)
        self._events = EventArchiveWriter(directory / "events.h5", self.width, self.height)
        self._rows: list[dict[str, Any]] = []
        self.closed = False

    def append_events(self, events: np.ndarray) -> None:
        """Append a chunk of canonical events (sorted, after every event already appended)."""
        self._events.append(events)

    @property
    def n_events(self) -> int:
        return self._events.n_events

    @property
    def n_samples(self) -> int:
        return len(self._rows)

    def _write_image(self, kind: str, img: np.ndarray | bytes | None, ext: str) -> str:
        if img is None:
            return ""
        rel = f"{kind}/{len(self._rows):06d}{ext}"
        path = self.directory / rel
        path.parent.mkdir(exist_ok=True)
        if isinstance(img, bytes | bytearray | memoryview):  # encoded by encode_image(.., ext)
            path.write_bytes(img)
            return rel
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise DatasetError(
                f"{self.name}: {kind} image must be uint8 (H,W) or (H,W,3), got {img.dtype} {img.shape}"
            )
        if not cv2.imwrite(str(path), img, _image_params(ext)):
            raise DatasetError(f"{path}: could not write image")
        return rel

    def add_sample(
        self,
        t_us: int,
        lat: float,
        lon: float,
        rgb_img: np.ndarray | bytes | None,
        aps_img: np.ndarray | bytes | None,
        split: str,
    ) -> int:
        """Add one place visit; images are BGR (or grayscale) uint8, or the bytes that
        :func:`encode_image` made of one for this writer's format (e.g. in a worker process).
        Returns the sample index."""
        if split not in SPLITS:
            raise DatasetError(f"{self.name}: split must be one of {SPLITS}, got {split!r}")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise DatasetError(f"{self.name}: position out of range: lat={lat} lon={lon}")
        if self._rows and int(t_us) < self._rows[-1]["t_us"]:
            raise DatasetError(
                f"{self.name}: samples must be added in time order ({self._rows[-1]['t_us']} -> {t_us} us)"
            )
        row = {
            "t_us": int(t_us),
            "lat": f"{float(lat):.8f}",
            "lon": f"{float(lon):.8f}",
            "rgb": self._write_image("rgb", rgb_img, self._rgb_ext),
            "aps": self._write_image("aps", aps_img, self._aps_ext),
            "split": split,
        }
        self._rows.append(row)
        return len(self._rows) - 1

    def close(self) -> dict[str, Any]:
        """Finish events.h5 and write frames.csv; returns the traverse's summary."""
        if not self.closed:
            self._events.close()
            with (self.directory / "frames.csv").open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(FRAMES_COLUMNS))
                w.writeheader()
                w.writerows(self._rows)
            self.closed = True
        counts = {s: sum(r["split"] == s for r in self._rows) for s in SPLITS}
        return {
            "samples": len(self._rows),
            "events": self._events.n_events,
            "t_first_us": self._events.t_first_us,
            "t_last_us": self._events.t_last_us,
            "splits": counts,
        }


class DatasetWriter:
    """Builds a dataset in ``<root>.tmp-<pid>`` and renames it to ``root`` on :meth:`close`.

    Usable as a context manager: on an exception the temporary directory is removed and
    ``root`` is left untouched.

    Args:
        root: final dataset directory.
        name: dataset name.
        sensor: event sensor (width, height) in pixels.
        rgb_size: consumer-camera image (width, height), or None.
        provenance: free-form dict stored in dataset.json (source, tool, parameters...);
            say honestly whether the data are synthetic.
        split: optional dict describing how the split was made (stored as dataset.json "split").
        overwrite: replace an existing ``root`` (otherwise that is a DatasetError).
        rgb_ext, aps_ext: image file formats (".jpg" JPEG quality 95, or ".png").
    """

    def __init__(
        self,
        root: str | os.PathLike,
        name: str,
        sensor: tuple[int, int],
        rgb_size: tuple[int, int] | None,
        provenance: dict[str, Any] | None = None,
        *,
        split: dict[str, Any] | None = None,
        overwrite: bool = False,
        rgb_ext: str = ".jpg",
        aps_ext: str = ".png",
    ):
        self.root = Path(root).absolute()
        if self.root.exists() and not overwrite:
            raise DatasetError(f"{self.root}: already exists (pass overwrite=True / --overwrite)")
        self.tmp = tmp_sibling(self.root)
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self.meta: dict[str, Any] = {
            "format": FORMAT,
            "name": name,
            "sensor": {"width": int(sensor[0]), "height": int(sensor[1])},
            "rgb": {"width": int(rgb_size[0]), "height": int(rgb_size[1])} if rgb_size else None,
            "traverses": [],
            "split": dict(split or {}),
            "provenance": dict(provenance or {}),
            "window_us": DEFAULT_WINDOW_US,
        }
        self._exts = (rgb_ext, aps_ext)
        self._traverses: dict[str, TraverseWriter] = {}
        self.closed = False

    def traverse(self, name: str) -> TraverseWriter:
        """The writer of traverse ``name`` (created on first call)."""
        if self.closed:
            raise DatasetError(f"{self.root}: writer already closed")
        if name not in self._traverses:
            if not name or "/" in name or name.startswith("."):
                raise DatasetError(f"invalid traverse name {name!r}")
            self._traverses[name] = TraverseWriter(
                self.tmp / name,
                name,
                (self.meta["sensor"]["width"], self.meta["sensor"]["height"]),
                self._exts,
            )
        return self._traverses[name]

    def close(self) -> Path:
        """Close every traverse, write dataset.json and atomically move the dataset into place."""
        if self.closed:
            return self.root
        stats = {name: tw.close() for name, tw in self._traverses.items()}
        self.meta["traverses"] = list(self._traverses)
        self.meta["stats"] = stats
        split = self.meta["split"]
        split.setdefault("counts", {s: sum(v["splits"][s] for v in stats.values()) for s in SPLITS})
        (self.tmp / "dataset.json").write_text(json.dumps(self.meta, indent=2) + "\n")
        replace_dir(self.tmp, self.root)
        self.closed = True
        log.info("wrote dataset %s (%d traverses)", self.root, len(stats))
        return self.root

    def abort(self) -> None:
        """Discard everything written so far."""
        for tw in self._traverses.values():
            tw._events.abort()
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.closed = True

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
