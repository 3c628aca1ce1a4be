"""The work directory of a build: embeddings in shards, so an interrupted build resumes.

``<out>/../.<out name>.work/`` holds ``work.json`` (what the shards were computed from: model
file hashes, database fingerprint, shard size) and, per shard ``i`` of ``shard_size`` database
rows, ``shard-<i>.retr.npy`` (float32 (n, Dr)), ``shard-<i>.cls.npy`` (float16 (n, F)),
``shard-<i>.edges.npy`` (uint8 (n, h, ceil(w/8)): packed edge maps, :mod:`evpr.events.edges`)
and ``shard-<i>.json`` (rows kept, images skipped). The ``.json`` is written last, atomically: a
shard without it (or without one of its arrays, e.g. one written before the edge maps were) is
not done. A build with a different key starts the work directory afresh.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.atomic import atomic_open, atomic_write_json
from evpr.core.errors import IndexDirError

log = logging.getLogger(__name__)


@dataclass
class Shard:
    """One shard's embeddings; ``rows`` are database rows (global) of the kept images."""

    retr: np.ndarray  # float32 (n, Dr)
    cls: np.ndarray  # float16 (n, F)
    rows: list[int]
    bad: list[dict[str, str]]  # {"path", "reason"} of the images skipped
    edges: np.ndarray  # uint8 (n, h, ceil(w/8)): packed bool (n, h, w) edge maps (pack_edges)


# A shard's arrays: file suffix -> (Shard field, dtype on disk).
_ARRAYS: dict[str, tuple[str, type]] = {
    "retr.npy": ("retr", np.float32),
    "cls.npy": ("cls", np.float16),
    "edges.npy": ("edges", np.uint8),
}


def default_work_dir(out: Path) -> Path:
    return out.with_name(f".{out.name}.work")


class WorkDir:
    """Shards of one build; takes an exclusive lock so two builds of one output cannot mix."""

    def __init__(self, path: Path, key: dict[str, Any], resume: bool = True):
        self.path = Path(path)
        self.key = key
        if self.path.exists() and not resume:
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.path / "lock", "a+")  # noqa: SIM115 (held until close())
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise IndexDirError(
                f"{self.path}: another build of this index is running (work directory locked)"
            ) from None
        work = self.path / "work.json"
        old = None
        with contextlib.suppress(OSError, ValueError):
            old = json.loads(work.read_text())
        if old != key:
            if old is not None:
                log.info(
                    "work dir %s is from another build (models/images changed): restarting", path
                )
            for p in self.path.iterdir():
                if p.name != "lock":
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
            atomic_write_json(work, key, indent=1)

    def _name(self, i: int, ext: str) -> Path:
        return self.path / f"shard-{i:05d}.{ext}"

    def done(self, i: int) -> bool:
        return all(self._name(i, e).is_file() for e in ("json", *_ARRAYS))

    def write(self, i: int, shard: Shard) -> None:
        for ext, (field, dtype) in _ARRAYS.items():
            arr = np.ascontiguousarray(getattr(shard, field), dtype=dtype)
            with atomic_open(self._name(i, ext)) as f:
                np.save(f, arr)
        atomic_write_json(self._name(i, "json"), {"rows": shard.rows, "bad": shard.bad})

    def read_meta(self, i: int) -> dict[str, Any]:
        """Shard ``i``'s ``{"rows": [...], "bad": [...]}`` without opening its arrays."""
        try:
            return json.loads(self._name(i, "json").read_text())
        except (OSError, ValueError) as exc:
            raise IndexDirError(
                f"{self.path}: shard {i} is unreadable ({exc}); rebuild with --no-resume"
            ) from None

    def read(self, i: int, mmap: bool = True) -> Shard:
        """Shard ``i`` (arrays memory-mapped by default)."""
        mode = "r" if mmap else None
        try:
            meta = json.loads(self._name(i, "json").read_text())
            arrays = {
                f: np.load(self._name(i, ext), mmap_mode=mode) for ext, (f, _) in _ARRAYS.items()
            }
        except (OSError, ValueError) as exc:
            raise IndexDirError(
                f"{self.path}: shard {i} is unreadable ({exc}); rebuild with --no-resume"
            ) from None
        if any(len(a) != len(meta["rows"]) for a in arrays.values()):
            raise IndexDirError(f"{self.path}: shard {i} is inconsistent; rebuild with --no-resume")
        return Shard(rows=list(meta["rows"]), bad=list(meta["bad"]), **arrays)

    def close(self, remove: bool = False) -> None:
        self._lock.close()
        if remove:
            shutil.rmtree(self.path, ignore_errors=True)


def train_sample(work: WorkDir, counts: list[int], n: int, seed: int) -> np.ndarray:
    """``n`` descriptors drawn uniformly without replacement across the shards."""
    total = sum(counts)
    pick = np.sort(np.random.default_rng(seed).choice(total, size=n, replace=False))
    starts = np.cumsum([0, *counts])
    out = []
    for i, c in enumerate(counts):
        sel = pick[(pick >= starts[i]) & (pick < starts[i] + c)] - starts[i]
        if len(sel):
            out.append(np.asarray(work.read(i).retr[sel], dtype=np.float32))
    return np.concatenate(out)


def read_shards(
    work: WorkDir, n_records: int, shard_size: int
) -> tuple[list[int], list, tuple[int, int]]:
    """(descriptors in each shard, the images skipped, (retrieval, classification) widths) of
    the embedded shards; an error when none of the ``n_records`` images could be read."""
    n_shards = (n_records + shard_size - 1) // shard_size
    metas = [work.read_meta(i) for i in range(n_shards)]  # arrays stay closed
    counts = [len(m["rows"]) for m in metas]
    bad = [b for m in metas for b in m["bad"]]
    if sum(counts) == 0:
        raise IndexDirError(f"none of the {n_records} database images could be read")
    if bad:
        log.warning("skipped %d unreadable or missing images (listed in the manifest)", len(bad))
    first = work.read(next(i for i, c in enumerate(counts) if c))
    dims = (first.retr.shape[1], first.cls.shape[1])
    del first
    return counts, bad, dims
