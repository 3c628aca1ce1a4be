"""``evpr index build``: embed a database of images and write an INDEX_DIR atomically.

Pipeline: list the images (dataset traverse or CSV) -> embed them with the image branch
(ONNX Runtime, ``evpr.runtime.models.ModelBundle``) and compute their edge maps for the edge
check (``ModelBundle.image_edges``; batches, shards in a work directory, resumable) -> train
the FAISS index on a sample if it needs training -> stream the shards into
``<out>.tmp-<pid>`` -> rename into place. See ``docs/index.md``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import IndexDirError
from evpr.runtime.index_store import EdgeLayout, sha256_file
from index_builder.assemble import assemble, make_index
from index_builder.atomic import cleanup_stale, sigterm_raises, staged_dir
from index_builder.embed import SKIP_HINT, embed_all
from index_builder.identity import model_identity, up_to_date, work_key
from index_builder.shards import WorkDir, default_work_dir, read_shards, train_sample
from index_builder.sources import (
    BadImageError,
    ImageRecord,
    SourceError,
    csv_records,
    dataset_records,
    fingerprint,
    missing_images,
)

log = logging.getLogger(__name__)

DEFAULT_MODELS = Path("demo/models")
DEFAULT_OUT = Path("demo/index")
# At most 512 MiB of float32 descriptors to train IVF/PCA/PQ on: 4096 at 32768-d, where FAISS's
# PCA took 169 CPU s on 4096 vectors and did not finish in 13 CPU min on 8192 (bench_index.py).
TRAIN_BYTES = 1 << 29
TRAIN_MAX = 100_000


def _records(
    dataset: Path | None, traverse: str, split: str | None, images: str, images_csv: Path | None
) -> tuple[list[ImageRecord], dict[str, Any]]:
    if (dataset is None) == (images_csv is None):
        raise SourceError("give exactly one of --dataset DIR or --images-csv FILE")
    if images_csv is not None:
        csv_path = Path(images_csv).expanduser().resolve()
        records = csv_records(csv_path)
        source = {"kind": "csv", "csv": str(csv_path), "csv_sha256": sha256_file(csv_path)}
    else:
        records = dataset_records(Path(dataset), traverse, split, images)
        source = {
            "kind": "dataset",
            "dataset": str(Path(dataset).expanduser().resolve()),
            "traverse": traverse,
            "split": split,
            "images": images,
        }
    source["fingerprint"] = fingerprint(records)
    source["images_listed"] = len(records)
    return records, source


def _check_factory(factory: str, search_params: str | None, dim: int) -> None:
    """A bad factory string or search parameters fail before any embedding (and are not
    stored to fail later, when the service opens the index)."""
    index = make_index(factory, dim)
    if search_params:
        import faiss

        try:
            faiss.ParameterSpace().set_index_parameters(index, search_params)
        except RuntimeError as exc:
            msg = str(exc).strip().splitlines()[-1].rsplit(":", 1)[-1].strip()
            raise IndexDirError(
                f"bad --search-params {search_params!r} for {factory!r} ({msg})"
            ) from None


def main(
    dataset: Path | None = None,
    traverse: str = "daytime",
    split: str | None = "test",
    images: str = "rgb",
    images_csv: Path | None = None,
    models: Path = DEFAULT_MODELS,
    out: Path = DEFAULT_OUT,
    factory: str = "Flat",
    batch_size: int = 16,
    skip_bad: bool = False,
    overwrite: bool = False,
    shard_size: int = 1024,
    threads: int | None = None,
    precision: str = "auto",
    backend: str = "auto",
    resume: bool = True,
    train_size: int | None = None,
    search_params: str | None = None,
    work_dir: Path | None = None,
    seed: int = 0,
    ray: str | None = None,
    workers: int | None = None,
) -> Path:
    """Build the index of a database of images; returns ``out``.

    Args:
        dataset, traverse, split, images: a dataset's traverse and split (``None``/``"all"``:
            every split), ``images`` = ``rgb`` (camera) or ``aps`` (DAVIS frames).
        images_csv: instead, a CSV of ``path, lat, lon[, id, timestamp]``.
        models: MODEL_DIR from ``evpr export`` (its image branch embeds the database).
        out: INDEX_DIR to write; kept as it is if already built from the same inputs.
        factory: FAISS index factory string (``Flat``, ``HNSW32``, ``PCAW256,IVF1024,PQ32``...).
        batch_size, shard_size: images per ONNX Runtime call / per resumable shard.
        skip_bad: skip missing or undecodable images (counted in the manifest) instead of failing.
        overwrite: rebuild even if ``out`` exists. resume: reuse shards of an interrupted build.
        train_size: descriptors to train IVF/PCA/PQ on (default: all, at most 100k / 512 MiB).
        search_params: FAISS search parameters stored in the manifest (default by factory).
        threads: inference threads (None: the backend's default).
        precision, backend: the runtime embedding the images (``auto``: as the service picks
            it, the fastest that passes the gate; see :mod:`evpr.runtime.selection`).
        ray: embed on Ray (:mod:`index_builder.ray_embed`): ``"local"`` starts a local Ray
            (or uses the one this process started), else a cluster address (``auto``,
            ``ray://head:10001``). None: in this process.
        workers: with ``ray``, embedding actors (default 2), each with ``threads`` CPUs
            (default 1); without ``ray`` an error (a local build is one process).
    """
    t_start = time.perf_counter()
    _check_args(batch_size, shard_size, train_size, threads, workers, ray)
    workers = 2 if workers is None else workers
    out = Path(out).expanduser().absolute()
    models = Path(models).expanduser().absolute()
    records, source = _records(dataset, traverse, split, images, images_csv)
    ident = model_identity(models)
    retr_dim = ident["model_json"].get("retrieval_dim")
    if retr_dim:
        _check_factory(factory, search_params, int(retr_dim))
    cleanup_stale(out)
    if out.exists() and not overwrite and up_to_date(out, ident, source, factory, search_params):
        log.info(
            "%s is up to date (same models, images and factory); pass --overwrite to rebuild", out
        )
        return out
    missing = missing_images(records)
    if missing and not skip_bad:
        first = ", ".join(str(r.path or r.id) for _, r in missing[:3])
        raise BadImageError(
            first, f"{len(missing)} of {len(records)} database images missing; {SKIP_HINT}"
        )

    if ray is not None:
        from index_builder.ray_embed import import_ray

        import_ray()  # before any work: a clear error when the extra is missing

    from evpr.runtime.models import ModelBundle

    bundle = ModelBundle.load(models, threads=threads, precision=precision, backend=backend)
    log.info("embedding with %s", bundle.runtime.key)
    if not retr_dim:  # model.json without it (older exports): checked with the loaded models
        _check_factory(factory, search_params, bundle.retrieval_dim)
    bundle.batch_size = batch_size  # images per ONNX Runtime call
    edges = EdgeLayout.of_bundle(bundle)
    key = work_key(ident, bundle, precision, source, shard_size, edges)
    with sigterm_raises():
        work = WorkDir(Path(work_dir) if work_dir else default_work_dir(out), key, resume)
        ok = False
        try:
            stats = _embed(
                bundle, models, records, work, shard_size, batch_size, skip_bad, ray, workers,
                threads,
            )  # fmt: skip
            counts, bad, dims = read_shards(work, len(records), shard_size)
            n_train = min(
                sum(counts), train_size or min(TRAIN_MAX, max(1000, TRAIN_BYTES // (4 * dims[0])))
            )
            sample = None
            if not make_index(factory, dims[0]).is_trained:
                sample = train_sample(work, counts, n_train, seed)
            build = {"batch_size": batch_size, "shard_size": shard_size, "threads": threads}
            extra = _manifest_extra(ident, bundle, precision, source, bad, build, stats)
            manifest = _write_index(
                out, work, records, counts, dims, factory, sample, search_params, extra, edges
            )
            ok = True
        finally:
            work.close(remove=ok)
    log.info(
        "wrote %s: %d images, %s, %d-d (%.1f s)", out, manifest["count"], factory, dims[0],
        time.perf_counter() - t_start,
    )  # fmt: skip
    return out


def _embed(
    bundle: Any,
    models: Path,
    records: list[ImageRecord],
    work: WorkDir,
    shard_size: int,
    batch_size: int,
    skip_bad: bool,
    ray: str | None,
    workers: int,
    threads: int | None,
) -> dict[str, Any]:
    """Embed ``records`` into ``work``'s shards, in this process or on Ray (``ray``: its
    address, ``workers`` actors); returns the embedding's statistics."""
    if ray is None:
        return embed_all(bundle, records, work, shard_size, batch_size, skip_bad)
    from index_builder.ray_embed import embed_all_ray

    stats = embed_all_ray(
        bundle, models, records, work, shard_size, batch_size, skip_bad, ray, workers, threads
    )
    stats["ray"] = {"address": ray, "workers": workers}
    return stats


def _manifest_extra(
    ident: dict[str, Any],
    bundle: Any,
    precision: str,
    source: dict[str, Any],
    bad: list,
    build: dict[str, Any],
    stats: dict[str, Any],
) -> dict[str, Any]:
    """What the manifest records besides the index: the models (``ident`` and the runtime's
    identity), the source, the images skipped, and the build (``build``: its batch size,
    shard size and threads; the runtime; ``stats``: the embedding's)."""
    return {
        "models": {**ident, "identity": getattr(bundle, "identity", None)},
        "source": source,
        "skipped": {"count": len(bad), "images": bad[:1000]},
        "build": {
            "tool": "evpr index build",
            **build,
            "precision": getattr(bundle, "precision", precision),
            "backend": getattr(bundle, "backend", "onnxruntime"),
            "embedding": stats,
        },
    }


def _check_args(
    batch_size: int,
    shard_size: int,
    train_size: int | None,
    threads: int | None,
    workers: int | None,
    ray: str | None,
) -> None:
    """:func:`main`'s sizes and counts: each >= 1, ``workers`` only with ``ray``."""
    if batch_size < 1 or shard_size < 1:
        raise IndexDirError(
            f"batch size and shard size must be >= 1, got {batch_size}, {shard_size}"
        )
    if train_size is not None and train_size < 1:
        raise IndexDirError(f"--train-size must be >= 1, got {train_size}")
    if threads is not None and threads < 1:
        raise IndexDirError(f"--threads must be >= 1, got {threads}")
    if workers is not None and ray is None:
        raise IndexDirError(
            "--workers sets the embedding actors of --ray; a local build is one process"
        )


def _write_index(
    out: Path,
    work: WorkDir,
    records: list[ImageRecord],
    counts: list[int],
    dims: tuple[int, int],
    factory: str,
    sample: np.ndarray | None,
    search_params: str | None,
    extra: dict[str, Any],
    edges: EdgeLayout,
) -> dict[str, Any]:
    """Stream the shards into the index (trained on ``sample`` if it needs training), written
    in a staging directory renamed to ``out``; returns its manifest."""
    n_shards = len(counts)

    def parts():
        for i in range(n_shards):
            sh = work.read(i)
            yield sh.retr, sh.cls, [records[r] for r in sh.rows], sh.edges

    with staged_dir(out) as tmp:
        manifest = assemble(
            tmp, parts, sum(counts), dims[0], dims[1], factory, sample, search_params, extra,
            edges=edges,
        )  # fmt: skip
    return manifest
