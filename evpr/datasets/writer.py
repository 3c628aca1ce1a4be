"""The streaming writer of the dataset format (:mod:`evpr.datasets.format`): a dataset is
built in ``<root>.tmp-<pid>`` traverse by traverse (events streamed into HDF5, samples and
their images) and renamed into place on close; a failure leaves ``root`` as it was."""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from evpr.core.atomic import replace_dir, tmp_sibling
from evpr.core.errors import DatasetError
from evpr.datasets.archive import EventArchiveWriter
from evpr.datasets.format import DEFAULT_WINDOW_US, FORMAT, FRAMES_COLUMNS, SPLITS

log = logging.getLogger(__name__)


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
