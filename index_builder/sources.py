"""Where the database images come from: a dataset traverse, or a user's CSV.

Both give a list of :class:`ImageRecord` (id, path, lat, lon, timestamp) in database order; the
row number in that list is the FAISS id. Images are read here too (BGR uint8, as OpenCV reads).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from evpr.core.errors import EvprError

IMAGE_KINDS = ("rgb", "aps")
CSV_REQUIRED = ("path", "lat", "lon")


class SourceError(EvprError):
    """The list of database images (dataset traverse or CSV) is malformed or empty."""


class BadImageError(EvprError):
    """A database image is missing or cannot be decoded."""

    def __init__(self, path: Path | str | None, reason: str):
        self.path, self.reason = path, reason
        super().__init__(f"{path}: {reason}")

    def __reduce__(self):  # picklable (raised on a Ray actor, re-raised by the driver)
        return type(self), (self.path, self.reason)


@dataclass(frozen=True)
class ImageRecord:
    """One database image.

    Attributes:
        id: the image's own id (text): the CSV's ``id`` column, else its path as written; for a
            dataset ``<traverse>/<row:06d>``.
        path: absolute image path (None: the dataset sample has no image of this kind).
        lat, lon: WGS84 degrees.
        timestamp: dataset: ``t_us`` (int, microseconds); CSV: the column's value (int, float
            or text), or None.
        route: the route (sequence) the image was recorded on: a dataset's traverse, a CSV's
            ``route`` column; None: no route order (sequence matching then uses GPS only).
        position: the image's position along its route (dataset: frame row; CSV: the
            ``position`` column, else the row order of the route's images in the file).
    """

    id: str
    path: Path | None
    lat: float
    lon: float
    timestamp: int | float | str | None = None
    route: str | None = None
    position: float | None = None


def dataset_records(
    dataset: Path, traverse: str = "daytime", split: str | None = "test", images: str = "rgb"
) -> list[ImageRecord]:
    """The images of one traverse (and split; None or ``"all"`` = every split) of a dataset."""
    from evpr.datasets.format import Dataset

    if images not in IMAGE_KINDS:
        raise SourceError(f"--images must be one of {', '.join(IMAGE_KINDS)}, got {images!r}")
    ds = Dataset.open(dataset)
    samples = ds.samples(traverse, None if split in (None, "all") else split)
    if not samples:
        raise SourceError(f"{ds.root}: traverse {traverse!r} has no samples in split {split!r}")
    return [
        ImageRecord(
            id=f"{s.traverse}/{s.index:06d}",
            path=s.rgb if images == "rgb" else s.aps,
            lat=float(s.lat),
            lon=float(s.lon),
            timestamp=int(s.t_us),
            route=s.traverse,
            position=float(s.index),
        )
        for s in samples
    ]


def _timestamp(text: str | None) -> int | float | str | None:
    text = (text or "").strip()
    if not text:
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def csv_records(path: Path) -> list[ImageRecord]:
    """Parse a database CSV: columns ``path, lat, lon`` and optional ``id, timestamp, route,
    position`` (the route order SeqSLAM matching uses; ``position`` defaults to the order of the
    route's rows in the file).

    Relative image paths are relative to the CSV's directory. Raises :class:`SourceError` naming
    the file, line and value of the first problem.
    """
    path = Path(path).expanduser()
    base = path.resolve().parent
    try:
        f = path.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise SourceError(f"{path}: cannot open the images CSV ({exc.strerror})") from None
    records: list[ImageRecord] = []
    seen: dict[str, int] = {}
    route_rows: dict[str, int] = {}  # rows seen per route: the default position
    with f:
        reader = csv.reader(f)
        try:
            header = [h.strip().lower() for h in next(reader)]
        except StopIteration:
            raise SourceError(f"{path}: empty file (expected a header path,lat,lon)") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise SourceError(f"{path}: not a CSV file ({exc})") from None
        missing = [c for c in CSV_REQUIRED if c not in header]
        if missing:
            raise SourceError(
                f"{path}: missing column(s) {', '.join(missing)} (header is {','.join(header)})"
            )
        col = {name: header.index(name) for name in header}
        try:
            for line, row in enumerate(reader, start=2):
                if not any(c.strip() for c in row):
                    continue
                if len(row) < len(header):
                    row = row + [""] * (len(header) - len(row))
                records.append(_parse_row(path, line, row, col, base, seen, route_rows))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise SourceError(f"{path}: line {reader.line_num}: not valid CSV ({exc})") from None
    if not records:
        raise SourceError(f"{path}: no image rows")
    return records


def _parse_row(
    path: Path,
    line: int,
    row: list[str],
    col: dict[str, int],
    base: Path,
    seen: dict[str, int],
    route_rows: dict[str, int],
) -> ImageRecord:
    where = f"{path}: line {line}"
    img = row[col["path"]].strip()
    if not img:
        raise SourceError(f"{where}: empty path")
    coords = []
    for name, limit in (("lat", 90.0), ("lon", 180.0)):
        text = row[col[name]].strip()
        try:
            v = float(text)
        except ValueError:
            raise SourceError(f"{where}: {name} {text!r} is not a number") from None
        if not math.isfinite(v) or abs(v) > limit:
            raise SourceError(f"{where}: {name} {v} is outside [-{limit:g}, {limit:g}]")
        coords.append(v)
    rid = row[col["id"]].strip() if "id" in col else ""
    rid = rid or img
    if rid in seen:
        raise SourceError(f"{where}: id {rid!r} already used on line {seen[rid]}")
    seen[rid] = line
    ts = _timestamp(row[col["timestamp"]]) if "timestamp" in col else None
    route = (row[col["route"]].strip() or None) if "route" in col else None
    position = None
    text = row[col["position"]].strip() if "position" in col else ""
    if text:
        try:
            position = float(text)
        except ValueError:
            raise SourceError(f"{where}: position {text!r} is not a number") from None
        if not math.isfinite(position):
            raise SourceError(f"{where}: position {text!r} is not finite")
        if route is None:
            raise SourceError(f"{where}: a position needs a route")
    elif route is not None:
        position = float(route_rows.get(route, 0))
    if route is not None:
        route_rows[route] = route_rows.get(route, 0) + 1
    p = Path(img).expanduser()
    path_ = p if p.is_absolute() else base / p
    return ImageRecord(rid, path_, coords[0], coords[1], ts, route, position)


def fingerprint(records: list[ImageRecord]) -> str:
    """sha256 over the records (ids, paths, positions, timestamps): the database's identity."""
    h = hashlib.sha256()
    for r in records:
        fields = [r.id, str(r.path), r.lat, r.lon, r.timestamp]
        if r.route is not None:  # indices without route order keep their fingerprint
            fields += [r.route, r.position]
        h.update(json.dumps(fields).encode())
        h.update(b"\n")
    return h.hexdigest()


def missing_images(records: list[ImageRecord]) -> list[tuple[int, ImageRecord]]:
    """(row, record) of the records whose image file does not exist (a cheap stat pass)."""
    return [(i, r) for i, r in enumerate(records) if r.path is None or not r.path.is_file()]


def read_image(record: ImageRecord) -> np.ndarray:
    """The record's image, BGR uint8 (h, w, 3). Raises :class:`BadImageError` with the reason."""
    if record.path is None:
        raise BadImageError(record.id, "no image of this kind for the sample")
    try:
        data = np.fromfile(record.path, dtype=np.uint8)
    except FileNotFoundError:
        raise BadImageError(record.path, "missing") from None
    except OSError as exc:
        raise BadImageError(record.path, f"unreadable ({exc.strerror or exc})") from None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise BadImageError(record.path, "not a decodable image (corrupt or unknown format)")
    return img
