"""Embedding the database images in batches, shard by shard, with images decoded ahead.

Each batch of decoded images gets its descriptors (``bundle.embed_images``) and its edge maps
for the edge check (``bundle.image_edges``, :mod:`evpr.events.edges`; stored packed).
Memory is bounded by one shard of descriptors plus two batches of decoded images, whatever the
size of the database; the shards go to the work directory as soon as they are complete.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
from tqdm import tqdm

from evpr.core.errors import IndexDirError
from evpr.events.edges import pack_edges
from index_builder.shards import Shard, WorkDir
from index_builder.sources import BadImageError, ImageRecord, read_image

log = logging.getLogger(__name__)

SKIP_HINT = "pass --skip-bad to skip unreadable images"


def _decode(records: Sequence[ImageRecord]) -> list[np.ndarray | BadImageError]:
    out: list[np.ndarray | BadImageError] = []
    for r in records:
        try:
            out.append(read_image(r))
        except BadImageError as exc:
            out.append(exc)
    return out


def embed_shard(
    bundle: Any,
    records: Sequence[ImageRecord],
    first_row: int,
    batch_size: int,
    skip_bad: bool,
    pool: ThreadPoolExecutor,
    progress: tqdm | None = None,
) -> Shard:
    """Embed ``records`` (database rows ``first_row ...``) with ``bundle.embed_images`` and
    compute their edge maps with ``bundle.image_edges``.

    Returns a :class:`Shard` of the images that could be read; raises :class:`BadImageError`
    on the first bad image unless ``skip_bad``.
    """
    batches = [records[i : i + batch_size] for i in range(0, len(records), batch_size)]
    futures: list[Future] = [pool.submit(_decode, b) for b in batches[:2]]
    retr_parts, cls_parts, edge_parts, rows, bad = [], [], [], [], []
    for bi, _batch in enumerate(batches):
        decoded = futures[bi].result()
        if bi + 2 < len(batches):
            futures.append(pool.submit(_decode, batches[bi + 2]))
        images, kept = [], []
        for j, item in enumerate(decoded):
            row = first_row + bi * batch_size + j
            if isinstance(item, BadImageError):
                if not skip_bad:
                    raise BadImageError(
                        item.path, f"{item.reason} (database row {row}); {SKIP_HINT}"
                    )
                log.warning("skipping %s: %s", item.path, item.reason)
                bad.append({"path": str(item.path), "reason": item.reason})
            else:
                images.append(item)
                kept.append(row)
        if images:
            retr, cls = bundle.embed_images(images)
            retr, cls = np.asarray(retr, dtype=np.float32), np.asarray(cls, dtype=np.float32)
            if retr.shape[0] != len(images) or cls.shape[0] != len(images):
                raise IndexDirError(
                    f"the model returned {retr.shape[0]} descriptors for {len(images)} images"
                )
            if not (np.isfinite(retr).all() and np.isfinite(cls).all()):
                raise IndexDirError(
                    f"the model produced NaN/inf for database rows {kept[0]}..{kept[-1]}"
                )
            retr_parts.append(retr)
            cls_parts.append(cls.astype(np.float16))
            edge_parts.append(_packed_edges(bundle, images))
            rows.extend(kept)
        if progress is not None:
            progress.update(len(decoded))
    if not rows:
        empty = _packed_edges(bundle, [])
        return Shard(np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float16), [], bad, empty)
    edges = np.concatenate(edge_parts)
    return Shard(np.concatenate(retr_parts), np.concatenate(cls_parts), rows, bad, edges)


def _packed_edges(bundle: Any, images: Sequence[np.ndarray]) -> np.ndarray:
    """uint8 (B, h, ceil(w/8)): ``bundle.image_edges(images)`` (bool (B, h, w)), packed."""
    edges = np.asarray(bundle.image_edges(images))
    if edges.ndim != 3 or edges.shape[0] != len(images):
        raise IndexDirError(f"the model returned edge maps {edges.shape} for {len(images)} images")
    return pack_edges(edges)


def shards_to_do(
    records: Sequence[ImageRecord], work: WorkDir, shard_size: int
) -> tuple[list[int], int]:
    """``(shard indices not yet in work, images in them)``; logs a resumed build."""
    n_shards = (len(records) + shard_size - 1) // shard_size
    todo = [i for i in range(n_shards) if not work.done(i)]
    if len(todo) < n_shards:
        log.info("resuming: %d of %d shards already embedded", n_shards - len(todo), n_shards)
    return todo, sum(len(records[i * shard_size : (i + 1) * shard_size]) for i in todo)


def embedding_stats(images: int, seconds: float) -> dict[str, float]:
    """The manifest's ``build.embedding``: images, seconds, images/s."""
    rate = images / seconds if seconds > 0 and images else 0.0
    return {"images": images, "seconds": round(seconds, 3), "images_per_s": round(rate, 2)}


def embed_all(
    bundle: Any,
    records: Sequence[ImageRecord],
    work: WorkDir,
    shard_size: int,
    batch_size: int,
    skip_bad: bool,
) -> dict[str, float]:
    """Embed every shard not yet in ``work``; returns {"images", "seconds", "images_per_s"}."""
    todo, total = shards_to_do(records, work, shard_size)
    t0 = time.perf_counter()
    with (
        ThreadPoolExecutor(max_workers=2, thread_name_prefix="decode") as pool,
        tqdm(total=total, unit="img", desc="embedding", disable=None, smoothing=0.1) as bar,
    ):
        for i in todo:
            part = records[i * shard_size : (i + 1) * shard_size]
            shard = embed_shard(bundle, part, i * shard_size, batch_size, skip_bad, pool, bar)
            work.write(i, shard)
    stats = embedding_stats(total, time.perf_counter() - t0)
    if total:
        log.info(
            "embedded %d images in %.1f s (%.1f images/s)",
            total,
            stats["seconds"],
            stats["images_per_s"],
        )
    return stats
