"""Embedding the database on a Ray cluster: ``evpr index build --ray [ADDRESS]``.

The local builder embeds shard after shard in one process (:func:`index_builder.embed.embed_all`);
this one runs the same shards as a Ray Data pipeline:

1. the image list, cut into the build's shards of ``shard_size`` rows, is a dataset of one row
   per shard not yet done (its records, pickled);
2. ``map_batches`` with an actor pool of ``workers`` :class:`ShardEmbedder` actors, each with
   ``threads`` CPUs and its own :class:`~evpr.runtime.models.ModelBundle` (the runtime the
   driver resolved, so every actor embeds with the same graphs): an actor reads and decodes
   its shard's images (two batches ahead, as locally) and embeds them, edge maps included,
   with :func:`index_builder.embed.embed_shard`, the local builder's own function;
3. the driver writes each shard to the work directory as it arrives (the local builder's
   :class:`~index_builder.shards.WorkDir`, so a killed build resumes from its finished shards,
   on Ray or locally), then the build goes on exactly as the local one: the FAISS training
   sample, assembly, atomic rename, manifest.

An actor that dies (its process killed, its node lost) is restarted by Ray and its shard retried
(Ray Data's actor defaults: ``max_restarts=-1``, ``max_task_retries=-1``). The image paths must
be readable by every node (a shared file system); the work directory and the output only by
the driver. Ray is the optional extra ``evpr[scale]``, imported only on this path.
"""

from __future__ import annotations

import logging
import pickle
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from evpr.core.errors import EvprError, IndexDirError
from index_builder.embed import embed_shard, embedding_stats, shards_to_do
from index_builder.shards import WorkDir
from index_builder.sources import ImageRecord

log = logging.getLogger(__name__)

RAY_HINT = "install the scale extra: pip install 'evpr[scale]' (Ray Data)"


def import_ray():
    """The ``ray`` module, or an error saying how to install it."""
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise IndexDirError(f"evpr index build --ray needs Ray; {RAY_HINT}") from None
    return ray


class ShardEmbedder:
    """A Ray Data actor: loads the image branch once, then embeds whole shards.

    Each input batch holds one row: ``shard`` (its index), ``first_row`` (its first database
    row) and ``records`` (the pickled :class:`ImageRecord` list). The output row carries the
    pickled :class:`~index_builder.shards.Shard` (descriptors, features and packed edge maps),
    or the evpr error (a bad image without ``skip_bad``) for the driver to raise, as the local
    build would.
    """

    def __init__(
        self,
        models: str,
        backend: str,
        precision: str,
        threads: int | None,
        batch_size: int,
        skip_bad: bool,
    ) -> None:
        from evpr.runtime.models import ModelBundle

        self.bundle = ModelBundle.load(
            Path(models), threads=threads, backend=backend, precision=precision
        )
        self.bundle.batch_size = batch_size
        self.batch_size, self.skip_bad = batch_size, skip_bad
        self.pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="decode")

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        shards, payloads = [], []
        for i, first, blob in zip(
            batch["shard"], batch["first_row"], batch["records"], strict=True
        ):
            records = pickle.loads(blob)
            try:
                result = embed_shard(
                    self.bundle, records, int(first), self.batch_size, self.skip_bad, self.pool
                )
            except EvprError as exc:  # a bad image...: the driver raises it, as locally
                result = exc
            shards.append(int(i))
            payloads.append(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
        return {"shard": np.array(shards), "shard_pickle": np.array(payloads, dtype=object)}


def connect(address: str | None) -> bool:
    """Use the Ray runtime already started in this process, else connect to ``address``
    (``auto``, ``ray://host:10001``...), else start a local one. True when this call started
    or connected it (the caller then shuts it down)."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address and address != "local":
        kwargs["address"] = address
    ray.init(**kwargs)
    return True


def embed_all_ray(
    bundle: Any,
    models: Path,
    records: Sequence[ImageRecord],
    work: WorkDir,
    shard_size: int,
    batch_size: int,
    skip_bad: bool,
    address: str | None,
    workers: int,
    threads: int | None,
) -> dict[str, float]:
    """Embed every shard not yet in ``work`` on Ray; the same contract and statistics as
    :func:`index_builder.embed.embed_all` (``bundle``: the driver's, for the runtime it chose),
    plus ``steady_images_per_s``: the rate after the first shard arrived, once the actors are
    up (``images_per_s`` includes starting them and loading their models)."""
    if workers < 1:
        raise IndexDirError(f"--workers must be >= 1, got {workers}")
    ray = import_ray()
    todo, total = shards_to_do(records, work, shard_size)
    if not todo:
        return embedding_stats(0, 0.0)
    started = connect(address)
    t0 = time.perf_counter()
    try:
        items = [
            {
                "shard": i,
                "first_row": i * shard_size,
                "records": pickle.dumps(list(records[i * shard_size : (i + 1) * shard_size])),
            }
            for i in todo
        ]
        ds = ray.data.from_items(items, override_num_blocks=len(items))
        ds = ds.map_batches(
            ShardEmbedder,
            fn_constructor_kwargs={
                "models": str(models),
                "backend": getattr(bundle, "backend", "onnxruntime"),
                "precision": getattr(bundle, "precision", "fp32"),
                "threads": threads,
                "batch_size": batch_size,
                "skip_bad": skip_bad,
            },
            batch_size=1,
            compute=ray.data.ActorPoolStrategy(size=workers),
            num_cpus=threads or 1,
        )
        log.info("embedding %d shards on Ray with %d actors", len(todo), workers)
        t_first, after_first = None, 0
        with tqdm(total=total, unit="img", desc="embedding (ray)", disable=None) as bar:
            for row in ds.iter_rows():
                shard = pickle.loads(row["shard_pickle"])
                if isinstance(shard, EvprError):
                    raise shard
                work.write(int(row["shard"]), shard)
                n = len(shard.rows) + len(shard.bad)
                bar.update(n)
                if t_first is None:
                    t_first = time.perf_counter()
                else:
                    after_first += n
    finally:
        if started:
            ray.shutdown()
    t_end = time.perf_counter()
    stats = embedding_stats(total, t_end - t0)
    # after the first shard: the actors are up, the rate a longer build approaches
    steady = after_first / (t_end - t_first) if t_first and t_end > t_first else None
    stats["steady_images_per_s"] = round(steady, 2) if steady else stats["images_per_s"]
    log.info(
        "embedded %d images on Ray in %.1f s (%.1f images/s; %.1f after the first shard)",
        total, stats["seconds"], stats["images_per_s"], stats["steady_images_per_s"],
    )  # fmt: skip
    return stats
