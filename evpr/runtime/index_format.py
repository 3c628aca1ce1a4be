"""The on-disk format of an index directory: its file names, its manifest and the edge
maps' layout, read without opening the index (no torch; faiss is imported on demand).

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import EvprError, IndexDirError
from evpr.core.hashing import sha256_file
from evpr.events.edges import EdgeConfig

FORMAT = "evpr-index/1"
INDEX_FILE = "index.faiss"
CLS_FILE = "cls_features.f16.npy"
EDGES_FILE = "edges.u1.npy"
META_FILE = "metadata.sqlite"
MANIFEST_FILE = "manifest.json"
DATA_FILES = (INDEX_FILE, CLS_FILE, META_FILE)  # every index has these; see data_files()
META_COLUMNS = ("id", "lat", "lon", "timestamp", "path")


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


def read_faiss(faiss, path: Path, mmap_index: bool):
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


def load_npy(path: Path) -> np.ndarray:
    """``np.load`` memory-mapped read-only; :class:`IndexDirError` when unreadable/truncated."""
    try:
        return np.load(path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise IndexDirError(f"{path}: unreadable .npy ({exc})") from None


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
