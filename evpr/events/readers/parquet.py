"""Parquet event tables (pyarrow), streamed by record batch.

The Brisbane-Event-VPR parquet layout: columns ``t`` (uint64, absolute µs), ``x``, ``y``,
``p`` (0/1); aliases as for npz are accepted, other columns are ignored. Geometry: the file's
key-value metadata ``width`` and ``height`` when present, else ``sensor`` (Brisbane's
DAVIS346 is 346x260). Integer t is µs, floating-point t is seconds.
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


def _geometry(metadata: dict | None) -> Sensor | None:
    if not metadata:
        return None
    try:
        return int(metadata[b"width"]), int(metadata[b"height"])
    except (KeyError, ValueError):
        return None


def open_parquet(path: Path, sensor: Sensor | None = None) -> Source:
    """Open a parquet event table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise EventFormatError(f"{path}: not a readable parquet file ({exc})") from None
    names = pf.schema_arrow.names
    cols = pick_columns(names, path)
    if cols is None:
        raise EventFormatError(
            f"{path}: the parquet table has columns {', '.join(names)}; x, y, t, p are needed"
        )
    width, height = resolve_geometry(path, "parquet", _geometry(pf.schema_arrow.metadata), sensor)

    def chunks() -> Iterator[np.ndarray]:
        batches = pf.iter_batches(batch_size=CHUNK_EVENTS, columns=list(cols.values()))
        while True:
            try:
                batch = next(batches)
            except StopIteration:
                return
            except (pa.ArrowException, OSError) as exc:
                raise EventFormatError(f"{path}: corrupt parquet data ({exc})") from None
            data = {}
            for k, v in cols.items():
                col = batch.column(v)
                if col.null_count:
                    raise EventFormatError(f"{path}: column {v!r} has {col.null_count} nulls")
                data[k] = col.to_numpy(zero_copy_only=False)
            yield columns_to_events(data, path)

    return Source("parquet", width, height, chunks())
