"""The index store: an INDEX_DIR opened for search. No torch; faiss is imported when loading.

The directory's files and manifest are :mod:`evpr.runtime.index_format`'s (``docs/index.md``);
this module re-exports its public names, so ``evpr.runtime.index_store`` stays the one import
for users of an index.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import IndexDirError
from evpr.core.hashing import sha256_file
from evpr.events.edges import EdgeConfig, unpack_edges
from evpr.runtime.backends import graphs_of
from evpr.runtime.index_format import (
    CLS_FILE,
    DATA_FILES,
    EDGES_FILE,
    FORMAT,
    INDEX_FILE,
    MANIFEST_FILE,
    META_COLUMNS,
    META_FILE,
    EdgeLayout,
    checksum_problems,
    data_files,
    import_faiss,
    load_npy,
    read_faiss,
    read_manifest,
)

log = logging.getLogger(__name__)

__all__ = [
    "CLS_FILE",
    "DATA_FILES",
    "EDGES_FILE",
    "FORMAT",
    "INDEX_FILE",
    "MANIFEST_FILE",
    "META_FILE",
    "EdgeLayout",
    "IndexStore",
    "META_COLUMNS",
    "checksum_problems",
    "data_files",
    "import_faiss",
    "read_manifest",
    "sha256_file",
]


class IndexStore:
    """An opened INDEX_DIR: FAISS search, classification features and metadata by row id.

    Safe for concurrent readers: the FAISS index is only searched, the features and edge maps
    are read-only memory maps and each thread gets its own read-only SQLite connection.
    """

    def __init__(
        self,
        index_dir: Path,
        manifest: dict,
        index: Any,
        cls: np.ndarray,
        edges: np.ndarray | None = None,
        edge_layout: EdgeLayout | None = None,
    ):
        self.index_dir = index_dir
        self.manifest = manifest
        self._index = index
        self._cls = cls
        self._edges = edges  # uint8 (N, h, ceil(w/8)) memory map, or None
        self._edge_layout = edge_layout
        # One read-only connection opened now, shared under a lock: it holds this version's
        # metadata file open, so an index update that replaces the directory while the store is
        # in use (evpr index add/remove) cannot make it read the next version's rows.
        uri = (index_dir / META_FILE).resolve().as_uri() + "?mode=ro&immutable=1"
        try:
            self._con: sqlite3.Connection | None = sqlite3.connect(
                uri, uri=True, check_same_thread=False
            )
        except sqlite3.Error as exc:
            raise IndexDirError(f"{index_dir / META_FILE}: cannot open ({exc})") from None
        self._con_lock = threading.Lock()
        self._cache_lock = threading.Lock()
        self._locations: np.ndarray | None = None
        self._route_order: tuple[np.ndarray, np.ndarray] | None | bool = False  # False: unread

    # -- loading ---------------------------------------------------------------------------
    @classmethod
    def load(
        cls,
        index_dir: str | os.PathLike,
        verify: bool = False,
        search_params: str | None = None,
        mmap_index: bool = False,
    ) -> IndexStore:
        """Open ``index_dir`` and check that its parts agree.

        Args:
            index_dir: an INDEX_DIR written by ``evpr index build``.
            verify: also recompute the sha256 of every file against the manifest (reads it all).
            search_params: FAISS ParameterSpace string (e.g. ``"nprobe=32"``, ``"efSearch=128"``)
                overriding the manifest's ``search_params``.
            mmap_index: memory-map ``index.faiss`` read-only instead of reading it: flat codes
                (``IO_FLAG_MMAP_IFC``; Flat, HNSW storage, PCA+Flat) or IVF lists
                (``IO_FLAG_MMAP``; FAISS refuses the two flags together on IVF) stay in the
                page cache, shared by every process that maps the file.

        An index built before the edge check (no ``edges`` block in its manifest) loads
        without edge maps: :attr:`has_edges` is False.

        Raises:
            IndexDirError: a file is missing, unreadable, or the counts/dims/checksums disagree.
        """
        faiss = import_faiss()
        index_dir = Path(index_dir)
        manifest = read_manifest(index_dir)
        layout = None
        if "edges" in manifest:
            layout = EdgeLayout.from_manifest(manifest["edges"], index_dir / MANIFEST_FILE)
        missing = [n for n in data_files(manifest) if not (index_dir / n).is_file()]
        if missing:
            raise IndexDirError(f"{index_dir}: missing file(s) {', '.join(missing)}")
        if verify:
            problems = checksum_problems(index_dir, manifest)
            if problems:
                raise IndexDirError(f"{index_dir}: {'; '.join(problems)}")
        index = read_faiss(faiss, index_dir / INDEX_FILE, mmap_index)
        feats = load_npy(index_dir / CLS_FILE)
        edges = None if layout is None else load_npy(index_dir / EDGES_FILE)
        store = cls(index_dir, manifest, index, feats, edges, layout)
        store._check_consistency()
        params = manifest.get("search_params", "") if search_params is None else search_params
        if params:
            try:
                faiss.ParameterSpace().set_index_parameters(index, params)
            except RuntimeError as exc:
                raise IndexDirError(
                    f"{index_dir}: bad search parameters {params!r} ({exc})"
                ) from None
        log.debug("opened index %s: %d vectors, %s", index_dir, len(store), manifest["factory"])
        return store

    def _check_consistency(self) -> None:
        m, d = self.manifest, self.index_dir
        n, dr, f = int(m["count"]), int(m["retrieval_dim"]), int(m["cls_dim"])
        if self._index.ntotal != n:
            raise IndexDirError(
                f"{d / INDEX_FILE}: holds {self._index.ntotal} vectors, manifest count is {n}"
            )
        if self._index.d != dr:
            raise IndexDirError(
                f"{d / INDEX_FILE}: dimension {self._index.d}, manifest retrieval_dim is {dr}"
            )
        if self._cls.dtype != np.float16 or self._cls.ndim != 2:
            raise IndexDirError(
                f"{d / CLS_FILE}: expected float16 (N, F), got {self._cls.dtype} {self._cls.shape}"
            )
        if self._cls.shape != (n, f):
            raise IndexDirError(
                f"{d / CLS_FILE}: shape {self._cls.shape}, manifest says ({n}, {f}) (count, cls_dim)"
            )
        if self._edge_layout is not None:
            want = (n, *self._edge_layout.packed_shape)
            e = self._edges
            if e is None or e.dtype != np.uint8 or e.shape != want:
                got = "nothing" if e is None else f"{e.dtype} {e.shape}"
                raise IndexDirError(
                    f"{d / EDGES_FILE}: expected uint8 {want} (count, h, ceil(w/8) of the "
                    f"manifest's {self._edge_layout.width} x {self._edge_layout.height} "
                    f"edge grid), got {got}"
                )
        try:
            rows = self._query("SELECT COUNT(*), MIN(row), MAX(row) FROM images")[0]
        except sqlite3.DatabaseError as exc:
            raise IndexDirError(f"{d / META_FILE}: unreadable SQLite metadata ({exc})") from None
        if rows[0] != n or (n and (rows[1] != 0 or rows[2] != n - 1)):
            raise IndexDirError(
                f"{d / META_FILE}: {rows[0]} rows (ids {rows[1]}..{rows[2]}), manifest count is {n}"
            )

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple]:
        """All rows of one metadata query (thread-safe)."""
        with self._con_lock:
            if self._con is None:
                raise IndexDirError(f"{self.index_dir}: the index store is closed")
            return self._con.execute(sql, params).fetchall()

    # -- queries ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._index.ntotal)

    @property
    def retrieval_dim(self) -> int:
        return int(self.manifest["retrieval_dim"])

    @property
    def cls_dim(self) -> int:
        return int(self.manifest["cls_dim"])

    @property
    def factory(self) -> str:
        return str(self.manifest["factory"])

    @property
    def faiss_index(self) -> Any:
        """The underlying ``faiss.Index`` (read-only use)."""
        return self._index

    def search(self, retr: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest database images of each query descriptor.

        Args:
            retr: float32 (B, Dr) or (Dr,) retrieval descriptors (L2-normalised, as the event
                branch outputs them).
            k: number of neighbours; clamped to ``len(self)``.

        Returns:
            distances float32 (B, k), squared L2 ascending (approximate for compressed
            indexes), and ids int64 (B, k): row ids for :meth:`cls_features` and
            :meth:`metadata`; -1 pads where an approximate index found fewer than k.
        """
        q = np.asarray(retr, dtype=np.float32)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.retrieval_dim:
            raise IndexDirError(
                f"query descriptors must be (B, {self.retrieval_dim}), got shape {q.shape}"
            )
        if not np.isfinite(q).all():
            raise IndexDirError("query descriptors contain NaN or inf")
        k = min(int(k), len(self))
        if k < 1:
            raise IndexDirError(
                f"k must be >= 1 and the index non-empty (k={k}, count={len(self)})"
            )
        dist, ids = self._index.search(np.ascontiguousarray(q), k)
        return dist, ids

    def _check_ids(self, ids: Any) -> np.ndarray:
        arr = np.asarray(ids, dtype=np.int64)
        if arr.size and (arr.min() < 0 or arr.max() >= len(self)):
            bad = arr[(arr < 0) | (arr >= len(self))].ravel()[:5].tolist()
            raise IndexDirError(f"ids out of range 0..{len(self) - 1}: {bad}")
        return arr

    def cls_features(self, ids: Any) -> np.ndarray:
        """Classification features of rows ``ids``: float32 ``ids.shape + (F,)``, e.g. (k, F)."""
        arr = self._check_ids(ids)
        return _gather(self._cls, arr).astype(np.float32, copy=False)

    # -- edge maps (the edge check, evpr.events.edges) ---------------------------------------
    @property
    def has_edges(self) -> bool:
        """Whether the index stores edge maps (indexes built before the edge check do not)."""
        return self._edge_layout is not None

    @property
    def edge_layout(self) -> EdgeLayout | None:
        """The edge maps' grid, frame grid and parameters; None without edge maps."""
        return self._edge_layout

    @property
    def edge_config(self) -> EdgeConfig | None:
        """The edge-check parameters the maps were computed with; None without edge maps."""
        return None if self._edge_layout is None else self._edge_layout.config

    @property
    def edge_grid(self) -> tuple[int, int] | None:
        """``(w, h)`` of the edge maps; None without edge maps."""
        lay = self._edge_layout
        return None if lay is None else (lay.width, lay.height)

    def packed_edges(self, ids: Any) -> np.ndarray:
        """Packed edge maps of rows ``ids``: uint8 ``ids.shape + (h, ceil(w/8))`` (as stored).

        Raises:
            IndexDirError: the index has no edge maps, or an id is out of range.
        """
        if self._edges is None:
            raise IndexDirError(
                f"{self.index_dir} has no edge maps (built before the edge check): the edge "
                "check is unavailable for it; rebuild it with 'evpr index build --overwrite'"
            )
        return np.asarray(_gather(self._edges, self._check_ids(ids)), dtype=np.uint8)

    def edges(self, ids: Any) -> np.ndarray:
        """Edge maps of rows ``ids`` (int, e.g. (K,)): bool ``ids.shape + (h, w)``, e.g.
        (K, h, w), for :func:`evpr.events.edges.edge_costs`.

        Raises:
            IndexDirError: the index has no edge maps, or an id is out of range.
        """
        packed = self.packed_edges(ids)
        assert self._edge_layout is not None  # packed_edges raised otherwise
        return unpack_edges(packed, self._edge_layout.width)

    def metadata(self, ids: Any) -> list[dict[str, Any]]:
        """Metadata of rows ``ids`` (1-D), in order: dicts with ``row`` (the FAISS id) and
        ``id`` (the image's own id), ``lat``, ``lon`` (degrees), ``timestamp``, ``path``."""
        arr = self._check_ids(ids).ravel()
        found: dict[int, dict[str, Any]] = {}
        uniq = sorted(set(arr.tolist()))
        for i in range(0, len(uniq), 500):
            chunk = uniq[i : i + 500]
            marks = ",".join("?" * len(chunk))
            cur = self._query(
                f"SELECT row, id, lat, lon, timestamp, path FROM images WHERE row IN ({marks})",
                chunk,
            )
            for row, *vals in cur:
                found[row] = {"row": row, **dict(zip(META_COLUMNS, vals, strict=True))}
        return [dict(found[int(i)]) for i in arr]

    def find(self, image_id: str) -> dict[str, Any] | None:
        """Metadata (as :meth:`metadata`) of the image whose own id is ``image_id``, or None
        when the index lists no such image."""
        hits = self._query(
            "SELECT row, id, lat, lon, timestamp, path FROM images WHERE id = ? LIMIT 1",
            (str(image_id),),
        )
        if not hits:
            return None
        row, *vals = hits[0]
        return {"row": row, **dict(zip(META_COLUMNS, vals, strict=True))}

    def locations(self) -> np.ndarray:
        """(N, 2) float64 latitude, longitude of every row, in row order (read once, 16 bytes
        a row; read-only)."""
        with self._cache_lock:
            if self._locations is None:
                rows = self._query("SELECT lat, lon FROM images ORDER BY row")
                out = np.asarray(rows, dtype=np.float64).reshape(len(self), 2)
                out.setflags(write=False)
                self._locations = out
            return self._locations

    def route_order(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The database's route order, for SeqSLAM matching: ``(routes, positions)``, int64
        (N,) route numbers (-1: no route; numbered in order of first appearance) and float64
        (N,) positions along them (NaN: none). None when no image has a route (indices built
        before route order was recorded, or a CSV without a ``route`` column). Read once."""
        with self._cache_lock:
            if self._route_order is False:
                self._route_order = self._read_route_order()
            return self._route_order

    def _read_route_order(self) -> tuple[np.ndarray, np.ndarray] | None:
        cols = {r[1] for r in self._query("PRAGMA table_info(images)")}
        if not {"route", "position"} <= cols:
            return None
        rows = self._query("SELECT route, position FROM images ORDER BY row")
        if not any(r[0] is not None for r in rows):
            return None
        names: dict[str, int] = {}
        routes = np.array(
            [-1 if r is None else names.setdefault(r, len(names)) for r, _ in rows], np.int64
        )
        positions = np.array([np.nan if p is None else p for _, p in rows], np.float64)
        positions[routes < 0] = np.nan
        routes.setflags(write=False)
        positions.setflags(write=False)
        return routes, positions

    # -- checks ----------------------------------------------------------------------------
    def verify_checksums(self) -> list[str]:
        """Problems found recomputing every file's sha256 (empty list: all match)."""
        return checksum_problems(self.index_dir, self.manifest)

    @property
    def graphs(self) -> str | None:
        """Which graphs embedded the database (``"fp32"``/``"int8"``), None if not recorded.

        Runtimes on the same graphs (ONNX Runtime or OpenVINO, fp32 or bf16) pass the same
        Recall@1 gate (:mod:`evpr.runtime.selection`), so any of them may serve the index."""
        precision = ((self.manifest.get("models") or {}).get("identity") or {}).get("precision")
        return graphs_of(precision) if precision else None

    def check_models(self, bundle: Any) -> str | None:
        """Why ``bundle`` (a :class:`evpr.runtime.models.ModelBundle`) is not the model set this
        index was built with, or None when it is."""
        built = self.manifest.get("models") or {}
        ident = dict(getattr(bundle, "identity", {}) or {})
        files = built.get("files") or {}
        theirs = _identity_files(ident)
        if files and theirs:
            for name in sorted(set(files) | set(theirs)):
                if name in files and name in theirs and files[name] != theirs[name]:
                    return (
                        f"{name} sha256 is {theirs[name][:12]}, index built with {files[name][:12]}"
                    )
            if not set(files) & set(theirs):
                return "the models' files share no name with those the index was built with"
        elif built.get("identity") and ident != built.get("identity"):
            return f"model identity {ident} differs from the index's {built.get('identity')}"
        precision = self.graphs
        if precision and ident.get("precision") and graphs_of(ident["precision"]) != precision:
            return (
                f"the models run the {graphs_of(ident['precision'])} graphs, the index was "
                f"embedded with the {precision} graphs"
            )
        for key, mine in (("retrieval_dim", self.retrieval_dim), ("cls_dim", self.cls_dim)):
            theirs_dim = ident.get(key)
            if theirs_dim is not None and int(theirs_dim) != mine:
                return f"{key} is {theirs_dim}, index has {mine}"
        return None

    def close(self) -> None:
        with self._con_lock:
            if self._con is not None:
                self._con.close()
                self._con = None

    def __repr__(self) -> str:
        return f"IndexStore({str(self.index_dir)!r}, count={len(self)}, factory={self.factory!r})"


def _gather(rows: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``rows[ids]`` of a memory-mapped (N, ...) array: ``ids.shape + rows.shape[1:]``.

    Sorted unique reads touch each memory-mapped page once."""
    uniq, inv = np.unique(ids.ravel(), return_inverse=True)
    out = np.asarray(rows[uniq])[inv.ravel()]
    return out.reshape(ids.shape + rows.shape[1:])


def _identity_files(ident: dict) -> dict[str, str]:
    """{file name: sha256} from a ModelBundle identity (``files`` dict or ``*.onnx`` keys)."""
    files = ident.get("files")
    if isinstance(files, dict):
        return {str(k): str(v) for k, v in files.items()}
    return {k: str(v) for k, v in ident.items() if k.endswith(".onnx") and isinstance(v, str)}
