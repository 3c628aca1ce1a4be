"""The index store: an INDEX_DIR opened for search. No torch; faiss is imported when loading.

Layout of INDEX_DIR (written by ``index_builder``, see ``docs/index.md``)::

    index.faiss            FAISS index of the retrieval descriptors (ids = row numbers 0..N-1)
    cls_features.f16.npy   float16 (N, F) classification features for re-ranking, memory-mapped
    edges.u1.npy           uint8 (N, h, ceil(w/8)) packed bool edge maps for the edge check
                           (:mod:`evpr.events.edges`), memory-mapped; optional (older indexes)
    metadata.sqlite        table ``images(row, id, lat, lon, timestamp, path[, route, position])``
    manifest.json          models, factory string, dims, count, sha256 of every file, the edge
                           maps' grid and parameters (``edges``), ...

The retrieval descriptors are L2-normalised by the network (NetVLAD, Sec. III-B of the paper),
so the L2 distance FAISS returns is ``2 - 2 cos``: the smaller the better.
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import EvprError, IndexDirError
from evpr.core.hashing import sha256_file
from evpr.events.edges import EdgeConfig, unpack_edges
from evpr.runtime.backends import graphs_of

log = logging.getLogger(__name__)

FORMAT = "evpr-index/1"
INDEX_FILE = "index.faiss"
CLS_FILE = "cls_features.f16.npy"
EDGES_FILE = "edges.u1.npy"
META_FILE = "metadata.sqlite"
MANIFEST_FILE = "manifest.json"
DATA_FILES = (INDEX_FILE, CLS_FILE, META_FILE)  # every index has these; see data_files()
META_COLUMNS = ("id", "lat", "lon", "timestamp", "path")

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
    "data_files",
    "import_faiss",
    "read_manifest",
    "sha256_file",
]


@dataclass(frozen=True)
class EdgeLayout:
    """What an index's edge maps are (the manifest's ``edges`` block).

    Attributes:
        width, height: the edge check's grid ``(w, h)``; a map is bool (h, w), stored packed
            8 cells a byte: uint8 (h, ceil(w / 8)) a row (:func:`evpr.events.edges.pack_edges`).
        frame_grid: ``(width, height)`` of the event frame grid the maps were computed for.
        config: the edge check's parameters the maps were computed with.
    """

    width: int
    height: int
    frame_grid: tuple[int, int]
    config: EdgeConfig

    @property
    def packed_shape(self) -> tuple[int, int]:
        """``(h, ceil(w / 8))``: one row of the edges file."""
        return self.height, (self.width + 7) // 8

    @classmethod
    def of_bundle(cls, bundle: Any) -> EdgeLayout:
        """The layout of the maps ``bundle.image_edges`` computes (a
        :class:`evpr.runtime.models.ModelBundle`: its ``edge_config`` and ``frame_grid``)."""
        config = bundle.edge_config
        fw, fh = (int(v) for v in bundle.frame_grid)
        w, h = config.grid(fw, fh)
        return cls(w, h, (fw, fh), config)

    def to_manifest(self) -> dict[str, Any]:
        """The manifest's ``edges`` block (JSON-able)."""
        return {
            "file": EDGES_FILE,
            "width": self.width,
            "height": self.height,
            "frame_grid": list(self.frame_grid),
            "config": self.config.to_dict(),
        }

    @classmethod
    def from_manifest(cls, block: Any, where: Path | str = MANIFEST_FILE) -> EdgeLayout:
        """Parse an ``edges`` block; raises :class:`IndexDirError` naming what is wrong."""
        try:
            if not isinstance(block, dict):
                raise TypeError(f"not an object: {block!r}")
            if block.get("file", EDGES_FILE) != EDGES_FILE:
                raise ValueError(f"file is {block.get('file')!r}, expected {EDGES_FILE!r}")
            fw, fh = (int(v) for v in block["frame_grid"])
            layout = cls(
                int(block["width"]),
                int(block["height"]),
                (fw, fh),
                EdgeConfig.from_dict(block["config"]),
            )
        except (EvprError, KeyError, TypeError, ValueError) as exc:
            raise IndexDirError(f"{where}: bad 'edges' block ({exc})") from None
        if (layout.width, layout.height) != layout.config.grid(fw, fh):
            raise IndexDirError(
                f"{where}: 'edges' grid {layout.width} x {layout.height} is not the check's grid "
                f"{layout.config.grid(fw, fh)} of frame grid {fw} x {fh}"
            )
        return layout


def data_files(manifest: dict[str, Any]) -> tuple[str, ...]:
    """The data files an index with this manifest has: :data:`DATA_FILES`, plus
    :data:`EDGES_FILE` when it has edge maps (indexes built before the edge check have none)."""
    return (*DATA_FILES, EDGES_FILE) if "edges" in manifest else DATA_FILES


def import_faiss() -> Any:
    """``import faiss`` without its loader's INFO lines about missing CPU-specific builds."""
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)
    import faiss

    return faiss


def read_manifest(index_dir: str | os.PathLike) -> dict[str, Any]:
    """Parse ``INDEX_DIR/manifest.json``; raises :class:`IndexDirError` naming what is wrong."""
    index_dir = Path(index_dir)
    if not index_dir.is_dir():
        raise IndexDirError(f"{index_dir}: no such index directory")
    path = index_dir / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise IndexDirError(
            f"{path}: missing (not an index directory, or an unfinished build)"
        ) from None
    except (OSError, ValueError) as exc:
        raise IndexDirError(f"{path}: unreadable JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise IndexDirError(f"{path}: format is {got!r}, expected {FORMAT!r}")
    for key in ("factory", "count", "retrieval_dim", "cls_dim", "checksums"):
        if key not in manifest:
            raise IndexDirError(f"{path}: missing key {key!r}")
    return manifest


def _read_faiss(faiss, path: Path, mmap_index: bool):
    """``faiss.read_index``; memory-mapped with the first flag set this index accepts."""
    ro = faiss.IO_FLAG_READ_ONLY
    tries = [faiss.IO_FLAG_MMAP | faiss.IO_FLAG_MMAP_IFC | ro, faiss.IO_FLAG_MMAP | ro]
    for k, flags in enumerate(tries if mmap_index else [0]):
        try:
            return faiss.read_index(str(path), flags)
        except RuntimeError as exc:
            if mmap_index and k + 1 < len(tries) and "mmap only supported" in str(exc):
                continue  # IVF: its inverted lists are mapped by IO_FLAG_MMAP alone
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "?"
            raise IndexDirError(f"{path}: unreadable FAISS index ({msg})") from None
    raise AssertionError("unreachable")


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
        index = _read_faiss(faiss, index_dir / INDEX_FILE, mmap_index)
        feats = _load_npy(index_dir / CLS_FILE)
        edges = None if layout is None else _load_npy(index_dir / EDGES_FILE)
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


def _load_npy(path: Path) -> np.ndarray:
    """``np.load`` memory-mapped read-only; :class:`IndexDirError` when unreadable/truncated."""
    try:
        return np.load(path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise IndexDirError(f"{path}: unreadable .npy ({exc})") from None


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


def checksum_problems(index_dir: Path, manifest: dict) -> list[str]:
    """Compare the sha256 of every data file (:func:`data_files`: the edge maps too, where the
    index has them) with ``manifest["checksums"]``."""
    problems = []
    sums = manifest.get("checksums") or {}
    for name in data_files(manifest):
        path = Path(index_dir) / name
        if name not in sums:
            problems.append(f"manifest has no checksum for {name}")
        elif not path.is_file():
            problems.append(f"{name} is missing")
        elif (got := sha256_file(path)) != sums[name]:
            problems.append(f"{name} sha256 {got[:12]}... != manifest {str(sums[name])[:12]}...")
    return problems
