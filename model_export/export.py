"""``evpr export``: a checkpoint -> MODEL_DIR (three ONNX graphs + model.json), parity-checked.

Layout of MODEL_DIR (see ``docs/export.md``)::

    event_branch.onnx        frame (B,1,H,W) float32 -> retrieval (B,Dr), classification (B,F)
    image_branch.onnx        image (B,3,H,W) float32 -> retrieval, classification
    reranker.onnx            query (B,F), candidates (B,K,F) -> scores (B,K) (logits)
    event_branch.int8.onnx   } with --quantize: static QDQ int8 versions of the branches
    image_branch.int8.onnx   }
    model.json               format, preset, config, preprocess, dims, opset, sha256 of every
                             file, checkpoint path + sha256, parity and int8 reports, ...

The directory is built in a temporary sibling ``<out>.tmp-<pid>`` and swapped into place
(:func:`evpr.core.atomic.replace_dir`), so a failed or interrupted export leaves no MODEL_DIR (or the
previous one); the next export removes what a killed one left (:func:`evpr.core.atomic.cleanup_stale`). An export that is
already done (same checkpoint sha256) is skipped unless ``overwrite``; asking for ``quantize``
on a done fp32 export adds the int8 graphs to it.
"""

from __future__ import annotations

import logging
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from evpr import __version__
from evpr.core.atomic import atomic_write_json, cleanup_stale, replace_dir, tmp_sibling
from evpr.core.errors import DatasetError, ModelError, is_int_at_least
from evpr.core.hashing import check_files, sha256_file
from evpr.events.edges import EdgeConfig
from evpr.runtime.models import (
    FP32_FILES,
    INT8_FILES,
    MODEL_FORMAT,
    MODEL_JSON,
    read_model_json,
)

log = logging.getLogger(__name__)


def _write_model_json(directory: Path, meta: dict[str, Any]) -> None:
    """``directory/model.json``, indented, atomically."""
    atomic_write_json(directory / MODEL_JSON, meta, indent=2, newline=True)


def _existing(out: Path, ck_sha: str, opset: int | None) -> dict[str, Any] | None:
    """model.json of a complete export of this checkpoint at ``out``; None if ``out`` is absent.

    Raises:
        ModelError: ``out`` exists but is something else (pass ``overwrite``).
    """
    if not out.exists():
        return None
    hint = "pass overwrite=True (--overwrite) to replace it"
    try:
        meta = read_model_json(out)
    except ModelError as exc:
        raise ModelError(
            f"{out} exists and is not a complete model directory ({exc}); {hint}"
        ) from None
    if (meta.get("checkpoint") or {}).get("sha256") != ck_sha:
        raise ModelError(f"{out} holds models exported from another checkpoint; {hint}")
    if opset is not None and meta.get("opset") != opset:
        raise ModelError(f"{out} was exported with opset {meta.get('opset')}, not {opset}; {hint}")
    problems = check_files(out, meta["files"])
    if problems:
        raise ModelError(f"{out} is corrupt ({', '.join(sorted(problems))}); {hint}")
    return meta


def _base_meta(ckpt: dict[str, Any], checkpoint: Path, ck_sha: str) -> dict[str, Any]:
    import onnxruntime
    import torch

    cfg = ckpt["config"]
    return {
        "format": MODEL_FORMAT,
        "preset": cfg.get("name"),
        "config": cfg,
        "preprocess": ckpt["preprocess"],
        "modality": ckpt.get("modality") or {"query": "event", "database": "rgb"},
        # the re-ranking depth with the best hybrid val Recall@1 in training (None: unknown),
        # and whether re-ranking beat the retrieval order there (the service's default)
        "rerank_depth": (ckpt.get("metrics") or {}).get("best_rerank_k"),
        "rerank": (ckpt.get("metrics") or {}).get("rerank_helps"),
        # the fused-score weight chosen with it (0: the paper's classifier order; evpr.core.scoring)
        "rerank_distance_weight": float(
            (ckpt.get("metrics") or {}).get("rerank_distance_weight") or 0.0
        ),
        # the edge check's weight chosen with them (0: none; evpr.events.edges) and its
        # parameters, which the index builder's edge maps follow
        "rerank_edge_weight": float((ckpt.get("metrics") or {}).get("rerank_edge_weight") or 0.0),
        "edge_check": (ckpt.get("metrics") or {}).get("edge_check") or EdgeConfig().to_dict(),
        # the calibrators of p_correct and their fix thresholds, fitted on val by the re-ranker
        # stage (None: an older checkpoint; the service then serves without p_correct)
        "calibration": (ckpt.get("metrics") or {}).get("calibration"),
        "retrieval_dim": int(cfg["num_clusters"]) * int(cfg["vlad_dim"]),
        "cls_dim": int(cfg["cls_dim"]),
        "opset": None,
        "files": {},
        "graphs": {
            "event_branch": {
                "file": FP32_FILES["event"],
                "inputs": {"frame": "float32 (B,C,H,W)"},
                "outputs": ["retrieval", "classification"],
            },
            "image_branch": {
                "file": FP32_FILES["image"],
                "inputs": {"image": "float32 (B,3,H,W)"},
                "outputs": ["retrieval", "classification"],
            },
            "reranker": {
                "file": FP32_FILES["reranker"],
                "inputs": {"query": "float32 (B,F)", "candidates": "float32 (B,K,F)"},
                "outputs": ["scores"],
            },
        },
        "checkpoint": {
            "path": str(checkpoint.resolve()),
            "sha256": ck_sha,
            "epoch": ckpt.get("epoch"),
            "metrics": ckpt.get("metrics") or {},
        },
        "quantized": False,
        "quantization": None,
        "serving_precision": "fp32",
        "parity": None,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "evpr_version": __version__,
        "torch_version": torch.__version__,
        "onnxruntime_version": onnxruntime.__version__,
    }


def _add_int8(
    net: Any,
    tmp: Path,
    meta: dict[str, Any],
    dataset: Path,
    n_parity: tuple[int, int],
    calib_samples: int,
    threads: int | None,
) -> None:
    """Quantise both branches into ``tmp`` and record the report in ``meta`` (in place); its
    Recall@1 change comes with the runtime table (:func:`_runtimes`)."""
    from model_export.checks import int8_parity, parity_inputs
    from model_export.inputs import query_and_database
    from model_export.quantize import quantize_graph

    spec, modality = meta["preprocess"], meta["modality"]
    calib: dict[str, Any] = {}
    for split in ("train", "val", "test"):  # calibrate on data parity does not use if possible
        try:
            q, d = query_and_database(dataset, spec, modality, calib_samples, calib_samples, split)
        except DatasetError as exc:  # an empty split: try the next one
            log.info("no calibration inputs in split %s (%s)", split, exc)
            continue
        calib = {"event": q, "image": d}
        break
    if not calib:
        raise ModelError(f"--quantize: no calibration inputs in {dataset}")
    report: dict[str, Any] = {"files": dict(INT8_FILES), "calibration_split": split, "graphs": {}}
    for role, input_name in (("event", "frame"), ("image", "image")):
        log.info("quantising %s (int8 QDQ, %d calibration inputs)", role, len(calib[role]))
        report["graphs"][role] = quantize_graph(
            tmp / FP32_FILES[role], tmp / INT8_FILES[role], input_name, calib[role].batches(8)
        )
        meta["files"][INT8_FILES[role]] = sha256_file(tmp / INT8_FILES[role])
    meta["quantized"] = True
    meta["quantization"] = report
    _write_model_json(tmp, meta)
    q, d, _ = parity_inputs(spec, modality, dataset, n_parity[0], n_parity[1])
    report["parity"] = int8_parity(net, tmp, q, d, threads)


def _runtimes(
    tmp: Path,
    meta: dict[str, Any],
    dataset: Path | None,
    n_parity: tuple[int, int],
    recall_sets: tuple[int | None, int | None],
    threads: int | None,
) -> dict[str, Any]:
    """The measured and gated runtime table (:mod:`model_export.runtimes`) of ``tmp``."""
    from model_export.checks import parity_inputs
    from model_export.inputs import query_and_database
    from model_export.runtimes import record_runtimes

    spec, modality = meta["preprocess"], meta["modality"]
    q, d, _ = parity_inputs(spec, modality, dataset, n_parity[0], n_parity[1])
    recall = None
    if dataset is not None:
        recall = query_and_database(dataset, spec, modality, recall_sets[0], recall_sets[1])
    return record_runtimes(tmp, meta, (q, d), recall, threads)


def main(
    checkpoint: Path,
    out: Path,
    dataset: Path | None = None,
    quantize: bool = False,
    opset: int | None = None,
    overwrite: bool = False,
    parity_queries: int = 32,
    parity_database: int = 32,
    calib_samples: int = 64,
    recall_queries: int | None = 500,
    recall_database: int | None = None,
    threads: int | None = None,
) -> Path:
    """Export ``checkpoint`` to the model directory ``out`` and check it; returns ``out``.

    Args:
        checkpoint: an evpr checkpoint (``evpr train``).
        out: the MODEL_DIR to write.
        dataset: dataset whose test split gives the parity inputs (None: synthetic inputs,
            recorded as such in model.json); required with ``quantize`` (calibration, Recall@1).
        quantize: also write int8 QDQ branch graphs, with their parity and Recall@1 change.
        opset: ONNX opset (None: the exporter's default).
        overwrite: replace an existing ``out``.
        parity_queries, parity_database: number of test samples in the parity check.
        calib_samples: calibration inputs per branch (train split).
        recall_queries, recall_database: caps of the int8 Recall@1 sets (None: all).
        threads: ONNX Runtime threads.

    Raises:
        ModelError: bad checkpoint, ``out`` exists (without overwrite), parity failed.
    """
    from evpr.learning.model.checkpoint import load_checkpoint
    from model_export.checks import fp32_parity, parity_inputs
    from model_export.graphs import export_graphs, graph_metadata
    from model_export.runtimes import int8_recall

    checkpoint, out = Path(checkpoint), Path(out)
    for name, v, lo, optional in (
        ("parity queries", parity_queries, 1, False),
        ("parity database images", parity_database, 1, False),
        ("calibration samples", calib_samples, 1, False),
        ("recall queries", recall_queries, 1, True),
        ("recall database", recall_database, 1, True),
        ("threads", threads, 1, True),
    ):
        if v is None and optional:
            continue
        if not is_int_at_least(v, lo):
            raise ModelError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not checkpoint.is_file():
        raise ModelError(f"checkpoint {checkpoint} does not exist")
    if quantize and dataset is None:
        raise ModelError("--quantize needs --dataset: int8 scales are calibrated on real inputs")
    ck_sha = sha256_file(checkpoint)
    done = None if overwrite else _existing(out, ck_sha, opset)
    if done is not None and (done["quantized"] or not quantize):
        log.info("%s is up to date with %s; skipping (use --overwrite to redo)", out, checkpoint)
        return out
    net, ckpt = load_checkpoint(checkpoint, "cpu")
    out.parent.mkdir(parents=True, exist_ok=True)
    cleanup_stale(out)
    tmp = tmp_sibling(out)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        if done is not None:  # a done fp32 export: add the int8 graphs
            shutil.copytree(out, tmp)
            meta = read_model_json(tmp)
        else:
            tmp.mkdir()
            meta = _base_meta(ckpt, checkpoint, ck_sha)
            meta["opset"] = export_graphs(net, tmp, meta["preprocess"], graph_metadata(meta), opset)
            meta["files"] = {n: sha256_file(tmp / n) for n in FP32_FILES.values()}
            _write_model_json(tmp, meta)
            q, d, desc = parity_inputs(
                meta["preprocess"], meta["modality"], dataset, parity_queries, parity_database
            )
            meta["parity"] = {"inputs": desc, **fp32_parity(net, tmp, q, d, threads)}
        if quantize:
            _add_int8(
                net,
                tmp,
                meta,
                Path(dataset),
                (parity_queries, parity_database),
                calib_samples,
                threads,
            )
        _write_model_json(tmp, meta)
        meta["runtime"] = _runtimes(
            tmp,
            meta,
            dataset,
            (parity_queries, parity_database),
            (recall_queries, recall_database),
            threads,
        )
        if meta.get("quantized"):
            meta["quantization"]["recall_at_1"] = int8_recall(meta["runtime"])
        meta["serving_precision"] = meta["runtime"]["choice"]["precision"]
        meta["serving_backend"] = meta["runtime"]["choice"]["backend"]
        _write_model_json(tmp, meta)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info(
        "exported %s -> %s (serving %s/%s)",
        checkpoint,
        out,
        meta["serving_backend"],
        meta["serving_precision"],
    )
    return out
