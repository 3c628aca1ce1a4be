"""Live index updates: ``evpr index add`` and ``evpr index remove``, without a rebuild.

An update writes the next version of INDEX_DIR beside it (``INDEX_DIR.tmp-<pid>``) and swaps it
in atomically (:func:`index_builder.atomic.replace_dir`): a killed update leaves the old version
as it was. The new version keeps the old one's FAISS training (an empty clone of its trained
index is filled: no retraining, so the IVF cells, PCA and PQ codebooks do not move), holds the
kept rows in their order followed by the added images, renumbered densely from 0, and its
manifest says ``version`` (the old one's + 1), ``parent`` (the old ``index_id``) and lists the
update in ``updates``.

The old rows' descriptors are read back from the index (``reconstruct``; IVF indexes get a
direct map first). For Flat and HNSW-Flat indexes that is exact; for PQ/SQ codes it is the
stored (quantised) vector, which re-encodes to the same codes up to float rounding. Their
features and edge maps (:mod:`evpr.events.edges`) are copied from their files; added images get
theirs computed as a build does. An index built before the edge check has no edge maps: it is
updated without them, with a warning that the edge check is unavailable for it until it is
rebuilt. A running service picks the new version up on ``POST /admin/reload`` (requests in
flight finish on the old one).
"""

from __future__ import annotations

import logging
import sqlite3
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import IndexDirError
from evpr.runtime.index_store import META_FILE, EdgeLayout, IndexStore, import_faiss
from index_builder.assemble import Part, assemble, faiss_message
from index_builder.atomic import cleanup_stale, staged_dir
from index_builder.sources import ImageRecord, csv_records

log = logging.getLogger(__name__)

CHUNK = 8192  # rows re-added per step (bounded memory at any descriptor size)
_MANIFEST_KEEP = ("models", "source", "skipped", "build", "train_size")


def _empty_clone(index: Any) -> Any:
    """An empty copy of ``index`` that keeps its training."""
    faiss = import_faiss()
    clone = faiss.clone_index(index)
    clone.reset()
    return clone


def _reconstructor(index: Any):
    """``f(lo, hi) -> float32 (hi-lo, D)`` reading stored vectors back from ``index``."""
    faiss = import_faiss()
    try:
        ivf = faiss.extract_index_ivf(index)
        ivf.make_direct_map()
    except RuntimeError:
        pass  # not an IVF index
    try:
        if index.ntotal:
            index.reconstruct_n(0, 1)
    except RuntimeError as exc:
        msg = faiss_message(exc)
        raise IndexDirError(
            f"this index type cannot give its vectors back ({msg}); rebuild it with "
            "'evpr index build --overwrite'"
        ) from None
    return lambda lo, hi: np.asarray(index.reconstruct_n(lo, hi - lo), dtype=np.float32)


def _rows(index_dir: Path) -> list[ImageRecord]:
    """Every row's record, in row order, from the index's metadata."""
    con = sqlite3.connect(f"{(index_dir / META_FILE).resolve().as_uri()}?mode=ro", uri=True)
    try:
        cur = con.execute(
            "SELECT id, path, lat, lon, timestamp, route, position FROM images ORDER BY row"
        )
        return [
            ImageRecord(i, None if p is None else Path(p), la, lo, ts, r, pos)
            for i, p, la, lo, ts, r, pos in cur
        ]
    finally:
        con.close()


def _part(
    retr: np.ndarray, cls: np.ndarray, records: list[ImageRecord], edges: np.ndarray | None
) -> Part:
    """An assembly part, with its packed edge maps when the index has them (not None)."""
    return (retr, cls, records) if edges is None else (retr, cls, records, edges)


def _old_parts(store: IndexStore, records: list[ImageRecord], keep: np.ndarray) -> Iterator[Part]:
    """The kept old rows (indices into the old rows, ascending) in chunks."""
    vectors = _reconstructor(store.faiss_index)
    for i in range(0, len(keep), CHUNK):
        rows = keep[i : i + CHUNK]
        lo, hi = int(rows[0]), int(rows[-1]) + 1
        retr = vectors(lo, hi)[rows - lo]
        cls = np.asarray(store.cls_features(rows), dtype=np.float32)
        edges = store.packed_edges(rows) if store.has_edges else None
        yield _part(retr, cls, [records[int(r)] for r in rows], edges)


def _warn_without_edges(store: IndexStore) -> None:
    """Log that an index built before the edge check stays without edge maps."""
    if not store.has_edges:
        log.warning(
            "%s has no edge maps (built before the edge check): updated without them, the edge "
            "check is unavailable for it; rebuild it ('evpr index build --overwrite') to get them",
            store.index_dir,
        )


def _write_version(
    store: IndexStore,
    parts,
    count: int,
    update: dict[str, Any],
) -> Path:
    """Assemble the next version into a sibling and swap it in; returns INDEX_DIR."""
    index_dir = store.index_dir
    old = store.manifest
    extra = {k: old[k] for k in _MANIFEST_KEEP if k in old}
    history = list(old.get("updates") or [])
    history.append(update)
    extra.update(
        version=int(old.get("version") or 1) + 1,
        parent=old.get("index_id"),
        updates=history[-100:],
    )
    with staged_dir(index_dir) as tmp:
        assemble(
            tmp,
            parts,
            count,
            store.retrieval_dim,
            store.cls_dim,
            store.factory,
            search_params=old.get("search_params"),
            extra=extra,
            index=_empty_clone(store.faiss_index),
            edges=store.edge_layout,
        )
    return index_dir


def add(
    index_dir: Path,
    images_csv: Path,
    models: Path,
    batch_size: int = 16,
    threads: int | None = None,
    skip_bad: bool = False,
) -> Path:
    """Add the images of ``images_csv`` (``path, lat, lon[, id, timestamp, route, position]``)
    to INDEX_DIR, embedded with ``models`` (the models the index was built with, checked).

    Raises:
        IndexDirError: an id already in the index (or twice in the CSV), other models (or other
            edge-check parameters than the index's edge maps), an index type that cannot give
            its vectors back.
    """
    from evpr.runtime.models import ModelBundle
    from index_builder.embed import embed_shard

    t0 = time.perf_counter()
    index_dir = Path(index_dir).absolute()
    cleanup_stale(index_dir)
    store = IndexStore.load(index_dir)
    new = csv_records(Path(images_csv))
    ids = [r.id for r in new]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
        raise IndexDirError(f"{images_csv}: ids listed twice: {', '.join(dup)}")
    present = [i for i in ids if store.find(i) is not None]
    if present:
        raise IndexDirError(
            f"{len(present)} id(s) already in {index_dir}: {', '.join(present[:5])} "
            "(remove them first, or give new ids)"
        )
    bundle = ModelBundle.load(models, threads=threads, graphs=store.graphs)
    problem = store.check_models(bundle)
    if problem:
        raise IndexDirError(f"{index_dir} was not built with {models}: {problem}")
    _check_edge_layout(store, bundle, models)
    _warn_without_edges(store)
    n_old = len(store)
    with ThreadPoolExecutor(2) as pool:
        shard = embed_shard(bundle, new, n_old, batch_size, skip_bad, pool)
    added = [new[r - n_old] for r in shard.rows]
    if not added:
        raise IndexDirError(f"none of the {len(new)} images of {images_csv} could be read")
    records = _rows(index_dir)
    keep = np.arange(n_old)

    def parts() -> Iterator[Part]:
        yield from _old_parts(store, records, keep)
        edges = shard.edges if store.has_edges else None
        yield _part(shard.retr, shard.cls.astype(np.float32), added, edges)

    update = {
        "op": "add",
        "images": len(added),
        "skipped": len(shard.bad),
        "csv": str(Path(images_csv).resolve()),
        "at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    _write_version(store, parts, n_old + len(added), update)
    store.close()
    log.info(
        "added %d images to %s (%d rows, %.1f s)",
        len(added),
        index_dir,
        n_old + len(added),
        time.perf_counter() - t0,
    )
    return index_dir


def remove(index_dir: Path, ids: Sequence[str], missing_ok: bool = False) -> Path:
    """Remove the images with these ids from INDEX_DIR (rows renumbered, order kept).

    Raises:
        IndexDirError: an id the index does not list (unless ``missing_ok``), or removing all.
    """
    t0 = time.perf_counter()
    index_dir = Path(index_dir).absolute()
    cleanup_stale(index_dir)
    store = IndexStore.load(index_dir)
    rows, unknown = [], []
    for i in dict.fromkeys(str(x) for x in ids):
        hit = store.find(i)
        (unknown.append(i) if hit is None else rows.append(int(hit["row"])))
    if unknown and not missing_ok:
        raise IndexDirError(f"{len(unknown)} id(s) not in {index_dir}: {', '.join(unknown[:5])}")
    if not rows:
        log.info("nothing to remove from %s", index_dir)
        return index_dir
    n_old = len(store)
    keep = np.setdiff1d(np.arange(n_old), np.asarray(rows))
    if len(keep) == 0:
        raise IndexDirError(f"removing all {n_old} images would leave an empty index")
    _warn_without_edges(store)
    records = _rows(index_dir)
    update = {
        "op": "remove",
        "images": len(rows),
        "ids": [records[r].id for r in sorted(rows)][:1000],
        "at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    _write_version(store, lambda: _old_parts(store, records, keep), len(keep), update)
    store.close()
    log.info(
        "removed %d images from %s (%d rows left, %.1f s)",
        len(rows),
        index_dir,
        len(keep),
        time.perf_counter() - t0,
    )
    return index_dir


def _check_edge_layout(store: IndexStore, bundle: Any, models: Path) -> None:
    """The added images' edge maps must be the index's kind (same grid and parameters)."""
    if store.edge_layout is None:
        return
    theirs = EdgeLayout.of_bundle(bundle)
    if theirs != store.edge_layout:
        raise IndexDirError(
            f"{store.index_dir}'s edge maps were computed with other edge-check parameters "
            f"({store.edge_layout.to_manifest()}) than {models} gives ({theirs.to_manifest()}); "
            "rebuild the index ('evpr index build --overwrite')"
        )


def read_ids(values: Sequence[str], ids_file: Path | None) -> list[str]:
    """Ids from the command line (comma-separated allowed) and/or a file (one a line)."""
    out = [v.strip() for val in values for v in val.split(",") if v.strip()]
    if ids_file is not None:
        out += [line.strip() for line in Path(ids_file).read_text().splitlines() if line.strip()]
    return out
