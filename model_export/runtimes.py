"""The runtime table of an export: every backend and precision this CPU runs, measured and
gated, with the choice ``auto`` serves (``model.json`` ``runtime``; see
:mod:`evpr.runtime.selection` for the gate).

Each row: latency of the event branch at batch 1 (a query) and of the image branch per image
(an index build), agreement of the descriptors with ONNX Runtime fp32 on the parity inputs,
and, with a dataset, Recall@1 (35 m) on the export's recall queries and its drop against the
reference.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.hashing import sha256_bytes
from evpr.runtime.backends import CHECK_INPUTS
from evpr.runtime.selection import (
    MAX_RECALL_DROP,
    MAX_UNMEASURED_REL,
    MIN_COSINE,
    REFERENCE,
    choose,
    gate,
    machine,
    measure,
    runtimes_here,
)
from model_export.inputs import InputSet

log = logging.getLogger(__name__)

TIMING_INPUTS = 8  # inputs per branch in the latency and agreement measurement
EXPORT_BUDGET_S = 4.0  # seconds of event-branch runs shared by the runtimes (a load: 0.5)


def save_check_inputs(
    model_dir: Path, meta: dict[str, Any], event: np.ndarray, image: np.ndarray
) -> None:
    """Write the real timing inputs to ``model_dir/check_inputs.npz`` (compressed float32,
    event (N,1,H,W) and image (N,3,H,W)) and list it in ``meta["files"]`` with its sha256: a
    load on another CPU re-checks the runtimes' descriptors on them
    (:func:`evpr.runtime.selection.check_inputs`). About 0.5 MB for ``lite``, 2 MB for ``paper``."""
    buf = io.BytesIO()  # written and hashed from the same bytes, not read back
    np.savez_compressed(buf, event=event.astype(np.float32), image=image.astype(np.float32))
    data = buf.getvalue()
    # model_dir: the export's own temporary directory, swapped in whole
    (Path(model_dir) / CHECK_INPUTS).write_bytes(data)
    meta.setdefault("files", {})[CHECK_INPUTS] = sha256_bytes(data)


def record_runtimes(
    model_dir: Path,
    meta: dict[str, Any],
    parity: tuple[InputSet, InputSet],
    recall: tuple[InputSet, InputSet] | None,
    threads: int | None = None,
) -> dict[str, Any]:
    """Measure and gate the runtimes of ``model_dir`` (its model.json written); returns the
    ``runtime`` record for model.json.

    Args:
        parity: (query, database) input sets; their first :data:`TIMING_INPUTS` inputs of
            each branch time it and compare its descriptors.
        recall: (query, database) sets of the Recall@1 gate, or None (no dataset: only runtimes
            on the fp32 graphs within the max relative error can pass).
    """
    from model_export.checks import recall_by_runtime

    runtimes = runtimes_here(meta, model_dir)
    q, d = parity
    ev = np.ascontiguousarray(q.array()[:TIMING_INPUTS])
    im = np.ascontiguousarray(d.array()[:TIMING_INPUTS])
    kind = "synthetic" if recall is None else "dataset"
    if recall is not None:
        save_check_inputs(model_dir, meta, ev, im)
    rows = measure(model_dir, meta, runtimes, ev, im, threads, EXPORT_BUDGET_S, inputs=kind)
    figures: dict[str, dict[str, Any]] = {}
    measured_on: dict[str, Any] | None = None
    if recall is not None:
        rec = recall_by_runtime(model_dir, runtimes, recall[0], recall[1], threads)
        ref = rec[REFERENCE.key]["recall_at_1"]
        for key, r in rec.items():
            figures[key] = {
                "recall_at_1": round(r["recall_at_1"], 4),
                "recall_drop": round(ref - r["recall_at_1"], 4),
            }
        first = next(iter(rec.values()))
        measured_on = {k: first[k] for k in ("n_queries", "n_unanswerable", "radius_m")}
        measured_on["n_database"] = len(recall[1])
    gate(rows, figures)
    choice = choose(rows)
    for r in rows:
        log.info(
            "runtime %s/%s: event %.2f ms, image %.2f ms/image, max rel %.1e, R@1 %s -> %s",
            r["backend"],
            r["precision"],
            r["event_ms"],
            r["image_ms_per_image"],
            r["max_rel"],
            r.get("recall_at_1", "-"),
            "serves" if choice.key == f"{r['backend']}/{r['precision']}" else r["reason"],
        )
    return {
        "machine": machine(threads),
        "candidates": rows,
        "choice": {"backend": choice.backend, "precision": choice.precision},
        "gate": {
            "max_recall_drop": MAX_RECALL_DROP,
            "max_unmeasured_rel": MAX_UNMEASURED_REL,
            "min_cosine": MIN_COSINE,
            "recall_queries": None if recall is None else len(recall[0]),
            "recall_database": None if recall is None else len(recall[1]),
        },
        "recall_set": measured_on,
    }


def int8_recall(record: dict[str, Any]) -> dict[str, Any] | None:
    """The int8 report's Recall@1 change (``model.json`` ``quantization.recall_at_1``), read
    from the runtime table: ONNX Runtime fp32 and int8 on the recall queries.

    Returns:
        ``{"fp32", "int8", "drop" (fp32 - int8), "n_queries", "n_unanswerable", "radius_m",
        "n_database"}``, or None when Recall@1 was not measured.
    """
    rows = {f"{r['backend']}/{r['precision']}": r for r in record["candidates"]}
    fp32, int8 = rows.get(REFERENCE.key, {}), rows.get("onnxruntime/int8", {})
    if record.get("recall_set") is None or int8.get("recall_at_1") is None:
        return None
    out = {"fp32": fp32["recall_at_1"], "int8": int8["recall_at_1"]}
    out["drop"] = out["fp32"] - out["int8"]
    out.update(record["recall_set"])
    log.info(
        "Recall@1 (35 m) fp32 %.3f, int8 %.3f (drop %+.3f) over %d queries",
        out["fp32"],
        out["int8"],
        out["drop"],
        out["n_queries"],
    )
    return out
