"""HDF5 event files (h5py), streamed in slices.

Layouts, looked for in this order:

1. 1-D datasets ``x``, ``y``, ``t``, ``p`` (aliases as for npz) at the root, or in a group
   ``events`` (the DSEC layout, whose optional root dataset ``t_offset`` is added to t);
2. one compound dataset ``events`` (root, or ``events/events``) with fields x, y, t, p.

Geometry: attributes ``width`` and ``height`` (or ``sensor_size`` / ``resolution`` =
(width, height)) on the dataset, its group, or the file root, else ``sensor``.
Integer t is µs, floating-point t is seconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import (
    CHUNK_EVENTS,
    Sensor,
    Source,
    columns_to_events,
    pick_columns,
    resolve_geometry,
)


def _attrs_geometry(objs) -> Sensor | None:
    for obj in objs:
        a = obj.attrs
        try:
            if "width" in a and "height" in a:
                return int(np.asarray(a["width"]).item()), int(np.asarray(a["height"]).item())
            for key in ("sensor_size", "resolution"):
                if key in a:
                    v = np.asarray(a[key]).ravel()
                    return int(v[0]), int(v[1])
        except (ValueError, IndexError, TypeError):
            continue
    return None


def _find(f, h5py, path: Path):
    """``(columns {x,y,t,p: dataset}, compound dataset or None, t_offset, geometry)``."""
    for group in (f, f.get("events")):
        if not isinstance(group, h5py.Group):
            continue
        names = [n for n, v in group.items() if isinstance(v, h5py.Dataset)]
        cols = pick_columns(names, path)
        if cols is not None:
            ds = {k: group[v] for k, v in cols.items()}
            t_offset = 0
            if "t_offset" in f and isinstance(f["t_offset"], h5py.Dataset):
                t_offset = int(np.asarray(f["t_offset"][()]).item())
            geo = _attrs_geometry([ds["x"], group, f])
            return ds, None, t_offset, geo
    for key in ("events", "events/events"):
        obj = f.get(key)
        if isinstance(obj, h5py.Dataset) and obj.dtype.names:
            cols = pick_columns(obj.dtype.names, path)
            if cols is None:
                raise EventFormatError(
                    f"{path}: dataset {key!r} has fields {', '.join(obj.dtype.names)}; "
                    "x, y, t, p are needed"
                )
            return cols, obj, 0, _attrs_geometry([obj, obj.parent, f])
    found = []
    f.visit(found.append)
    raise EventFormatError(
        f"{path}: no event datasets (x, y, t, p or a compound 'events') in the HDF5 file; "
        f"it holds: {', '.join(found[:20]) or 'nothing'}"
    )


def open_hdf5(path: Path, sensor: Sensor | None = None) -> Source:
    """Open an HDF5 event file; reads slices of :data:`CHUNK_EVENTS` events."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise EventFormatError(f"{path}: not a readable HDF5 file ({exc})") from None
    try:
        cols, compound, t_offset, geo = _find(f, h5py, path)
        if compound is None:
            lengths = {k: d.shape for k, d in cols.items()}
            if len({s for s in lengths.values()}) != 1 or len(lengths["t"]) != 1:
                raise EventFormatError(f"{path}: event datasets differ in shape: {lengths}")
            n = lengths["t"][0]
        else:
            if compound.ndim != 1:
                raise EventFormatError(f"{path}: 'events' must be 1-D, it is {compound.shape}")
            n = compound.shape[0]
        width, height = resolve_geometry(path, "HDF5", geo, sensor)
    except BaseException:
        f.close()
        raise

    def chunks() -> Iterator[np.ndarray]:
        with f:
            for a in range(0, n, CHUNK_EVENTS):
                b = min(a + CHUNK_EVENTS, n)
                try:
                    if compound is None:
                        part = {k: d[a:b] for k, d in cols.items()}
                    else:
                        rec = compound[a:b]
                        part = {k: rec[v] for k, v in cols.items()}
                except OSError as exc:
                    raise EventFormatError(
                        f"{path}: events {a}..{b} cannot be read (truncated? {exc})"
                    ) from None
                ev = columns_to_events(part, path)
                if t_offset:
                    ev["t"] += t_offset
                yield ev

    return Source("hdf5", width, height, chunks())
