"""NumPy files: ``.npy`` (one structured array) and ``.npz`` (columns or a structured array).

Layouts accepted:

- ``.npy``: a 1-D structured array with fields x, y, t, p (aliases: ``timestamp``/``ts`` for
  t, ``polarity``/``on`` for p). It is memory-mapped and streamed in slices.
- ``.npz``: 1-D arrays ``x``, ``y``, ``t``, ``p`` (same aliases), or one structured array
  (``events``, or the only array), plus optional geometry: scalars ``width`` and ``height``,
  or a 2-vector ``sensor_size`` / ``resolution`` = (width, height).

Integer ``t`` is in µs; floating-point ``t`` is in seconds (rounded to µs). A plain 2-D array
is refused: its column order cannot be known.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import (
    Sensor,
    Source,
    columns_to_events,
    pick_columns,
    resolve_geometry,
    slices,
)


def _structured_columns(arr: np.ndarray, path: Path, what: str) -> dict[str, str]:
    if arr.dtype.names is None:
        raise EventFormatError(
            f"{path}: {what} is a plain {arr.ndim}-D {arr.dtype} array: its column order is "
            "unknown; save a structured array with fields x, y, t, p (or an npz of columns)"
        )
    if arr.ndim != 1:
        raise EventFormatError(f"{path}: {what} must be 1-D, it has shape {arr.shape}")
    cols = pick_columns(arr.dtype.names, path)
    if cols is None:
        raise EventFormatError(
            f"{path}: {what} has fields {', '.join(arr.dtype.names)}; x, y, t, p are needed"
        )
    return cols


def open_npy(path: Path, sensor: Sensor | None = None) -> Source:
    """Open an ``.npy`` structured event array (memory-mapped)."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, SyntaxError...
        raise EventFormatError(f"{path}: not a readable .npy file ({exc})") from None
    cols = _structured_columns(arr, path, "the array")
    width, height = resolve_geometry(
        path,
        "npy",
        None,
        sensor,
        lambda: columns_to_events({k: arr[v] for k, v in cols.items()}, path),
    )

    def chunks() -> Iterator[np.ndarray]:
        for a, b in slices(arr):
            part = arr[a:b]
            yield columns_to_events({k: part[v] for k, v in cols.items()}, path)

    return Source("npy", width, height, chunks())


def _npz_geometry(z, path: Path) -> Sensor | None:
    try:
        if "width" in z.files and "height" in z.files:
            return int(np.asarray(z["width"]).item()), int(np.asarray(z["height"]).item())
        for key in ("sensor_size", "resolution"):
            if key in z.files:
                v = np.asarray(z[key]).ravel()
                return int(v[0]), int(v[1])
    except (ValueError, IndexError, TypeError) as exc:
        raise EventFormatError(f"{path}: unreadable geometry entry ({exc})") from None
    return None


def open_npz(path: Path, sensor: Sensor | None = None) -> Source:
    """Open an ``.npz`` archive of event columns or of one structured array (loaded whole)."""
    try:
        z = np.load(path, allow_pickle=False)
        names = list(z.files)
        geometry = _npz_geometry(z, path)
        cols = pick_columns(names, path)
        if cols is not None:
            data = {k: z[v] for k, v in cols.items()}
        else:
            structured = [n for n in names if n not in ("width", "height", "sensor_size")]
            key = (
                "events" if "events" in names else (structured[0] if len(structured) == 1 else None)
            )
            if key is None:
                raise EventFormatError(
                    f"{path}: the npz holds {', '.join(names) or 'nothing'}; expected arrays "
                    "x, y, t, p or one structured array 'events'"
                )
            arr = z[key]
            fields = _structured_columns(arr, path, f"array {key!r}")
            data = {k: arr[v] for k, v in fields.items()}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise EventFormatError(f"{path}: not a readable .npz file ({exc})") from None
    for k, v in data.items():
        if np.ndim(v) != 1:
            raise EventFormatError(f"{path}: column {k!r} must be 1-D, it has shape {v.shape}")
    width, height = resolve_geometry(path, "npz", geometry, sensor)
    events = columns_to_events(data, path)
    return Source("npz", width, height, iter([events]))
