"""Writing the files of an INDEX_DIR from embedded parts, in one streaming pass.

``assemble(dest, parts, ...)`` trains the FAISS index on a sample (if its factory needs
training), then for each part adds the descriptors to the index, copies the classification
features into a float16 ``.npy`` opened as a memory map (and the packed edge maps into
``edges.u1.npy``, likewise, when given an :class:`~evpr.runtime.index_store.EdgeLayout`), and
inserts the metadata rows; finally it writes ``index.faiss`` and ``manifest.json`` (checksums of
the data files).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import sqlite3
from collections.abc import Callable, Iterable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from evpr import __version__
from evpr.core.errors import IndexDirError
from evpr.runtime.index_store import (
    CLS_FILE,
    EDGES_FILE,
    FORMAT,
    INDEX_FILE,
    MANIFEST_FILE,
    META_FILE,
    EdgeLayout,
    data_files,
    import_faiss,
    sha256_file,
)
from index_builder.sources import ImageRecord

log = logging.getLogger(__name__)

# One part: descriptors float32 (n, Dr), features (n, F), and the n records, in row order;
# with edge maps, also their packed maps uint8 (n, h, ceil(w/8)) last.
Part = (
    tuple[np.ndarray, np.ndarray, Sequence[ImageRecord]]
    | tuple[np.ndarray, np.ndarray, Sequence[ImageRecord], np.ndarray]
)

SCHEMA = """
CREATE TABLE images (
    row INTEGER PRIMARY KEY,   -- FAISS id
    id TEXT NOT NULL UNIQUE,   -- the image's own id
    lat REAL NOT NULL,         -- WGS84 degrees
    lon REAL NOT NULL,
    timestamp NUMERIC,         -- dataset: t_us (microseconds); CSV: as given
    path TEXT,                 -- source image
    route TEXT,                -- route (sequence) the image belongs to: dataset traverse, CSV route
    position REAL              -- its position along that route (frame order); SeqSLAM uses both
);
"""


def faiss_message(exc: BaseException) -> str:
    """The last line of a FAISS error (its C++ exception text), or ``""``."""
    text = str(exc).strip()
    return text.splitlines()[-1] if text else ""


def make_index(factory: str, dim: int) -> Any:
    """``faiss.index_factory(dim, factory, L2)``; raises :class:`IndexDirError` for a bad string.

    IVF-PQ's polysemous training is switched off: only polysemous (Hamming-filtered) search
    uses it, and it made training ~7x slower (65 s vs 10 s CPU for 10k vectors, PQ32).
    """
    faiss = import_faiss()
    try:
        index = faiss.index_factory(int(dim), factory, faiss.METRIC_L2)
    except RuntimeError as exc:
        msg = faiss_message(exc)
        raise IndexDirError(
            f"bad FAISS factory string {factory!r} for {dim}-d descriptors ({msg}); "
            "e.g. Flat, HNSW32, PCAW256,IVF1024,PQ32"
        ) from None
    try:
        ivf = faiss.downcast_index(faiss.extract_index_ivf(index))
    except RuntimeError:  # not an IVF index
        return index
    if hasattr(ivf, "do_polysemous_training"):
        ivf.do_polysemous_training = False
    return index


def default_search_params(index: Any, factory: str) -> str:
    """Search-time parameters stored in the manifest: IVF ``nprobe``, HNSW ``efSearch``.

    From ``benchmarks/bench_index.py`` (10k synthetic 1024-d, PCA256,IVF256,PQ32): nprobe 8
    (nlist/32) found the true image first for 0.66 of the queries, nprobe 32 (nlist/8) for
    0.85, Flat 0.96, at 0.2 ms vs 4.7 ms a query. Hence nprobe = max(16, nlist/8) and
    efSearch = 128 (64: 0.94, 256: 0.96 with PCA256,HNSW32).
    """
    faiss = import_faiss()
    params = []
    try:
        ivf = faiss.extract_index_ivf(index)
        params.append(f"nprobe={min(ivf.nlist, max(16, ivf.nlist // 8))}")
    except RuntimeError:
        pass
    if re.search(r"HNSW", factory):
        params.append("efSearch=128")
    return ",".join(params)


def drop_pca_training_matrix(index: Any) -> int:
    """Free the PCA eigenvector matrix FAISS keeps after training (``PCAMatrix.PCAMat``, up to
    d x d floats: 4 MiB at 1024-d, 4 GiB at 32768-d) and would write into index.faiss; only the
    projection ``A, b`` it derived is used to transform. Returns the bytes freed."""
    faiss = import_faiss()
    index = faiss.downcast_index(index)
    if not isinstance(index, faiss.IndexPreTransform):
        return 0
    freed = 0
    for i in range(index.chain.size()):
        vt = faiss.downcast_VectorTransform(index.chain.at(i))
        if isinstance(vt, faiss.PCAMatrix) and vt.is_trained:
            freed += 4 * vt.PCAMat.size()
            vt.PCAMat.clear()
    return freed


def train_index(index: Any, sample: np.ndarray, factory: str) -> None:
    """Train ``index`` on ``sample`` float32 (n, Dr); wraps FAISS's errors (too few vectors)."""
    if index.is_trained:
        return
    log.info("training %s on %d descriptors", factory, len(sample))
    try:
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
    except RuntimeError as exc:
        msg = faiss_message(exc)
        raise IndexDirError(
            f"cannot train {factory!r} on {len(sample)} descriptors ({msg}); "
            "use a smaller nlist/PQ or the exact 'Flat' index for a database this small"
        ) from None
    drop_pca_training_matrix(index)


def _row(row: int, r: ImageRecord) -> tuple:
    ts = r.timestamp
    path = None if r.path is None else str(r.path)
    return (row, r.id, r.lat, r.lon, ts, path, r.route, r.position)


def assemble(
    dest: Path,
    parts: Callable[[], Iterable[Part]],
    count: int,
    retr_dim: int,
    cls_dim: int,
    factory: str = "Flat",
    train_sample: np.ndarray | None = None,
    search_params: str | None = None,
    extra: dict[str, Any] | None = None,
    index: Any | None = None,
    edges: EdgeLayout | None = None,
) -> dict[str, Any]:
    """Write ``index.faiss``, ``cls_features.f16.npy``, ``metadata.sqlite``, ``manifest.json``
    (and ``edges.u1.npy`` with ``edges``).

    Args:
        dest: an existing empty directory.
        parts: called once; yields the parts in row order, ``count`` rows in all (with
            ``edges``: each with its packed edge maps, see :data:`Part`).
        train_sample: descriptors to train the index on (required when the factory needs it).
        search_params: FAISS ParameterSpace string; None: :func:`default_search_params`.
        extra: more manifest keys (models, source, build information).
        index: an empty FAISS index already trained for ``factory`` to fill (an update keeps
            its index's training); None: a new one, trained on ``train_sample`` if needed.
        edges: the layout of the parts' edge maps, written to ``edges.u1.npy`` and the
            manifest's ``edges`` block; None: an index without edge maps.

    Returns:
        The manifest written.
    """
    faiss = import_faiss()
    if index is None:
        index = make_index(factory, retr_dim)
    elif index.ntotal != 0 or not index.is_trained:
        raise IndexDirError("assemble needs an empty, trained index to fill")
    needs_training = not index.is_trained
    if needs_training:
        if train_sample is None:
            raise IndexDirError(f"factory {factory!r} needs training descriptors")
        train_index(index, train_sample, factory)
    feats = np.lib.format.open_memmap(
        dest / CLS_FILE, mode="w+", dtype=np.float16, shape=(count, cls_dim)
    )
    edge_rows = None
    if edges is not None:
        edge_rows = np.lib.format.open_memmap(
            dest / EDGES_FILE, mode="w+", dtype=np.uint8, shape=(count, *edges.packed_shape)
        )
    con = sqlite3.connect(dest / META_FILE)
    try:
        con.executescript(SCHEMA)
        row = 0
        for part in parts():
            retr, cls, records, packed = _split_part(part, edges)
            n = len(records)
            if n == 0:
                continue
            if retr.shape != (n, retr_dim) or cls.shape != (n, cls_dim):
                raise IndexDirError(
                    f"part of {n} rows has descriptors {retr.shape} and features {cls.shape}, "
                    f"expected (n, {retr_dim}) and (n, {cls_dim})"
                )
            if row + n > count:
                raise IndexDirError(f"more than the announced {count} rows")
            index.add(np.ascontiguousarray(retr, dtype=np.float32))
            feats[row : row + n] = np.asarray(cls, dtype=np.float16)
            if edge_rows is not None:
                edge_rows[row : row + n] = _check_packed(packed, n, edge_rows.shape[1:])
            try:
                con.executemany(
                    "INSERT INTO images VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    [_row(row + j, r) for j, r in enumerate(records)],
                )
            except sqlite3.IntegrityError as exc:
                raise IndexDirError(
                    f"duplicate image id in rows {row}..{row + n - 1} ({exc})"
                ) from None
            row += n
        if row != count:
            raise IndexDirError(f"got {row} rows, expected {count}")
        con.commit()
    finally:
        con.close()
    feats.flush()
    if edge_rows is not None:
        edge_rows.flush()
    del feats, edge_rows
    params = default_search_params(index, factory) if search_params is None else search_params
    faiss.write_index(index, str(dest / INDEX_FILE))
    edges_block = {} if edges is None else {"edges": edges.to_manifest()}
    files = data_files(edges_block)
    checksums = {name: sha256_file(dest / name) for name in files}
    manifest = {
        "format": FORMAT,
        "index_id": sha256_text(json.dumps(checksums, sort_keys=True))[:16],
        "factory": factory,
        "metric": "L2",
        "search_params": params,
        "retrieval_dim": int(retr_dim),
        "cls_dim": int(cls_dim),
        "count": int(count),
        "cls_dtype": "float16",
        **edges_block,
        "train_size": len(train_sample) if needs_training and train_sample is not None else None,
        **(extra or {}),
        "checksums": checksums,
        "sizes": {name: (dest / name).stat().st_size for name in files},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "evpr_version": __version__,
        "faiss_version": faiss.__version__,
    }
    (dest / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, default=str) + "\n")
    return manifest


def _split_part(
    part: Part, edges: EdgeLayout | None
) -> tuple[np.ndarray, np.ndarray, Sequence[ImageRecord], np.ndarray | None]:
    """``(retr, cls, records, packed edges or None)`` of a part; its edge maps are required
    exactly when the index gets them (``edges``)."""
    retr, cls, records, *rest = part
    if (edges is not None) != (len(rest) == 1) or len(rest) > 1:
        want = "(retr, cls, records, edges)" if edges is not None else "(retr, cls, records)"
        raise IndexDirError(f"a part has {len(part)} items, expected {want}")
    return retr, cls, records, (rest[0] if rest else None)


def _check_packed(packed: Any, n: int, row_shape: tuple[int, ...]) -> np.ndarray:
    """A part's packed edge maps, checked: uint8 ``(n, *row_shape)``."""
    arr = np.asarray(packed)
    if arr.dtype != np.uint8 or arr.shape != (n, *row_shape):
        raise IndexDirError(
            f"part of {n} rows has edge maps {arr.dtype} {arr.shape}, expected uint8 "
            f"(n, {', '.join(map(str, row_shape))}) (packed, the manifest's edge grid)"
        )
    return arr


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()
