"""Checks of an exported MODEL_DIR against its checkpoint: fp32 parity (enforced), int8 parity and
Recall@1 change (reported), and ``evpr export --verify``."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import ModelError
from evpr.core.hashing import check_files, sha256_file
from evpr.runtime.models import ModelBundle, read_model_json
from evpr.runtime.selection import Runtime
from model_export.inputs import InputSet, query_and_database, synthetic_inputs
from model_export.parity import (
    failures,
    parity_report,
    recall_at_1,
    torch_embed,
    torch_rerank,
)

log = logging.getLogger(__name__)


def parity_inputs(
    spec: dict[str, Any],
    modality: dict[str, str],
    dataset: Path | None,
    n_query: int,
    n_database: int,
) -> tuple[InputSet, InputSet, dict[str, Any]]:
    """Query and database inputs for parity: the dataset's test split, else synthetic ones.

    Returns:
        (query set, database set, description for model.json).
    """
    if dataset is not None:
        q, d = query_and_database(dataset, spec, modality, n_query, n_database, split="test")
        desc = {
            "source": "dataset",
            "dataset": str(Path(dataset).resolve()),
            "split": "test",
            "query_traverses": sorted(set(q.traverses)),
            "database_traverses": sorted(set(d.traverses)),
        }
    else:
        log.warning("no dataset given: parity runs on deterministic synthetic inputs")
        q = synthetic_inputs(spec, modality["query"], n_query, seed=0)
        d = synthetic_inputs(spec, modality["database"], n_database, seed=1)
        desc = {"source": "synthetic", "dataset": None, "seed": [0, 1]}
    desc.update(n_query=len(q), n_database=len(d))
    return q, d, desc


def _bundle_rerank(bundle: ModelBundle):
    return lambda q, c: bundle.rerank(q, c)


def fp32_parity(
    net: Any, model_dir: Path, query: InputSet, database: InputSet, threads: int | None = None
) -> dict[str, Any]:
    """ONNX Runtime fp32 graphs of ``model_dir`` against the PyTorch ``net``.

    Raises:
        ModelError: an output differs beyond the tolerance or the top-10 ranking changes.
    """
    bundle = ModelBundle.load(model_dir, threads=threads, precision="fp32")
    rep = _parity(net, bundle, query, database)
    if not rep["passed"]:
        raise ModelError(
            f"parity check of {model_dir} against its checkpoint failed: "
            + "; ".join(failures(rep))
        )
    log.info(
        "fp32 parity ok: max rel error %.1e (retrieval), top-%d ranking unchanged for %d queries",
        rep["event_branch"]["retrieval"]["max_rel"],
        rep["ranking"]["k"],
        rep["ranking"]["n_queries"],
    )
    return rep


def int8_parity(
    net: Any, model_dir: Path, query: InputSet, database: InputSet, threads: int | None = None
) -> dict[str, Any]:
    """The int8 branch graphs against PyTorch (figures only, nothing enforced)."""
    bundle = ModelBundle.load(model_dir, threads=threads, precision="int8")
    return _parity(net, bundle, query, database, rtol=None)


def _embed_all(bundle: ModelBundle, s: InputSet, role: str) -> np.ndarray:
    run = bundle.embed_event_inputs if role == "event" else bundle.embed_image_inputs
    return np.concatenate([run(x)[0] for x in s.batches(32)])


def recall_by_runtime(
    model_dir: Path,
    runtimes: list[Runtime],
    query: InputSet,
    database: InputSet,
    threads: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Retrieval Recall@1 (35 m) of the queries against the database on each runtime.

    Returns:
        ``{runtime key: {"recall_at_1", "n_queries", "n_unanswerable", "radius_m"}}``.
    """
    out = {}
    for rt in runtimes:
        bundle = ModelBundle.load(
            model_dir, threads=threads, backend=rt.backend, precision=rt.precision
        )
        q = _embed_all(bundle, query, "event")
        d = _embed_all(bundle, database, "image")
        out[rt.key] = recall_at_1(q, query.latlon, d, database.latlon)
    return out


def verify(model_dir: Path, dataset: Path | None = None, threads: int | None = None) -> dict:
    """Re-check an exported MODEL_DIR: file hashes, checkpoint, fp32 parity (and int8 figures).

    The dataset defaults to the one the export used (when it still exists); without any, the
    synthetic inputs. Raises :class:`ModelError` on any failure; returns the report.
    """
    from evpr.learning.model.checkpoint import load_checkpoint

    model_dir = Path(model_dir)
    if threads is not None and threads < 1:
        raise ModelError(f"threads must be >= 1, got {threads}")
    meta = read_model_json(model_dir)
    problems = check_files(model_dir, meta["files"])
    if problems:
        detail = "; ".join(f"{model_dir / n}: {p}" for n, p in problems.items())
        raise ModelError(f"model directory {model_dir} is corrupt or incomplete: {detail}")
    ck = meta.get("checkpoint") or {}
    ck_path = Path(ck.get("path") or "")
    if not ck_path.is_file():
        raise ModelError(f"{model_dir}: its checkpoint {ck_path} is missing; cannot verify parity")
    if sha256_file(ck_path) != ck.get("sha256"):
        raise ModelError(f"{model_dir}: checkpoint {ck_path} changed since the export (sha256)")
    if dataset is None:
        recorded = ((meta.get("parity") or {}).get("inputs") or {}).get("dataset")
        if recorded and Path(recorded).is_dir():
            dataset = Path(recorded)
    net, _ = load_checkpoint(ck_path, "cpu")
    inp = (meta.get("parity") or {}).get("inputs") or {}
    q, d, desc = parity_inputs(
        meta["preprocess"],
        meta.get("modality") or {"query": "event", "database": "rgb"},
        dataset,
        int(inp.get("n_query") or 32),
        int(inp.get("n_database") or 32),
    )
    rep: dict[str, Any] = {"model_dir": str(model_dir), "files": "ok", "inputs": desc}
    rep["parity"] = fp32_parity(net, model_dir, q, d, threads)
    if meta.get("quantized"):
        rep["int8_parity"] = int8_parity(net, model_dir, q, d, threads)
    return rep


def _parity(net: Any, bundle: Any, query: InputSet, database: InputSet, **kw: Any) -> dict:
    """:func:`parity_report` of the checkpoint's branches and re-ranker against ``bundle``'s
    graphs on the same inputs (``kw``: its tolerances)."""
    return parity_report(
        torch_embed(net.event_branch),
        torch_embed(net.image_branch),
        torch_rerank(net.reranker),
        bundle.embed_event_inputs,
        bundle.embed_image_inputs,
        _bundle_rerank(bundle),
        query.array(),
        database.array(),
        **kw,
    )
