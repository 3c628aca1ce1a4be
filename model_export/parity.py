"""Parity of the exported graphs (ONNX Runtime) against the PyTorch network.

Stated tolerances (fp32 export; a failure fails the export):

- every output (retrieval descriptor, classification feature, reranker logit):
  ``max |onnx - torch| <= FP32_RTOL * max |torch|`` over the whole batch (a relative-to-scale
  error; ONNX Runtime and PyTorch differ by float32 summation order only, ~1e-6);
- the top-10 retrieval ranking of every query over the database (L2 distance of the retrieval
  descriptors, as FAISS ranks them) is the same; two candidates whose PyTorch squared distances
  differ by less than :data:`TIE_EPS` (unit descriptors: distances in [0, 4]) are a tie, and a
  swap of tied candidates is not a change.

For int8 graphs the same figures are reported (not enforced), with the top-10 overlap and the
Recall@1 change of :func:`recall_at_1`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from evpr.core.errors import ModelError

log = logging.getLogger(__name__)

FP32_RTOL = 1e-3
TIE_EPS = 1e-4
TOP_K = 10

Embed = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def torch_embed(branch: Any, batch_size: int = 16) -> Embed:
    """A numpy (B,C,H,W) -> (retr, cls) function running a PyTorch ``Branch`` on CPU."""
    import torch

    def run(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        retr, cls = [], []
        dev = next(branch.parameters()).device
        with torch.inference_mode():
            for i in range(0, len(x), batch_size):
                r, c = branch(torch.from_numpy(x[i : i + batch_size]).to(dev))
                retr.append(r.float().cpu().numpy())
                cls.append(c.float().cpu().numpy())
        return np.concatenate(retr), np.concatenate(cls)

    return run


def torch_rerank(reranker: Any) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A numpy (q (B,F), c (B,K,F)) -> (B,K) function running the PyTorch reranker."""
    import torch

    def run(q: np.ndarray, c: np.ndarray) -> np.ndarray:
        dev = next(reranker.parameters()).device
        with torch.inference_mode():
            out = reranker(torch.from_numpy(q).to(dev), torch.from_numpy(c).to(dev))
        return out.float().cpu().numpy()

    return run


def compare(ref: np.ndarray, got: np.ndarray, rtol: float | None = FP32_RTOL) -> dict[str, Any]:
    """Error figures of ``got`` against ``ref`` (same shape); ``ok`` when within ``rtol``."""
    if ref.shape != got.shape:
        raise ModelError(f"parity: output shape {got.shape} differs from PyTorch's {ref.shape}")
    diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
    scale = float(np.abs(ref).max()) or 1.0
    a = ref.reshape(len(ref), -1).astype(np.float64)
    b = got.reshape(len(got), -1).astype(np.float64)
    den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    cos = np.where(den > 0, (a * b).sum(1) / np.maximum(den, 1e-300), 1.0)
    rep = {
        "max_abs": float(diff.max(initial=0.0)),
        "max_rel": float(diff.max(initial=0.0)) / scale,
        "min_cosine": float(cos.min(initial=1.0)),
        "shape": list(ref.shape),
    }
    if rtol is not None:
        rep["ok"] = bool(rep["max_rel"] <= rtol)
    return rep


def sq_distances(q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Squared L2 distances (Q, M) between rows of q (Q, D) and d (M, D), float64."""
    q, d = q.astype(np.float64), d.astype(np.float64)
    return (q * q).sum(1)[:, None] - 2.0 * q @ d.T + (d * d).sum(1)[None, :]


def top_k(q: np.ndarray, d: np.ndarray, k: int = TOP_K) -> np.ndarray:
    """Indices (Q, min(k, M)) of the nearest database rows, nearest first (stable ties)."""
    return np.argsort(sq_distances(q, d), axis=1, kind="stable")[:, : min(k, len(d))]


def ranking_check(
    q_ref: np.ndarray, d_ref: np.ndarray, q: np.ndarray, d: np.ndarray, k: int = TOP_K
) -> dict[str, Any]:
    """Does the top-``k`` ranking from (q, d) equal the reference one, up to ties?"""
    dist_ref = sq_distances(q_ref, d_ref)
    rank_ref = np.argsort(dist_ref, axis=1, kind="stable")[:, : min(k, len(d_ref))]
    rank = top_k(q, d, k)
    changed, first = 0, None
    overlap = []
    for i in range(len(rank)):
        overlap.append(len(set(rank[i]) & set(rank_ref[i])) / rank.shape[1])
        gap = np.abs(dist_ref[i, rank[i]] - dist_ref[i, rank_ref[i]])
        bad = (rank[i] != rank_ref[i]) & (gap >= TIE_EPS)
        if bad.any():
            changed += 1
            if first is None:
                j = int(np.argmax(bad))
                first = (
                    f"query {i}, rank {j + 1}: {int(rank[i, j])} instead of {int(rank_ref[i, j])}"
                )
    return {
        "k": int(rank.shape[1]),
        "n_queries": len(rank),
        "n_changed": changed,
        "first_change": first,
        "mean_overlap": float(np.mean(overlap)) if overlap else 1.0,
        "top1_agreement": float(np.mean(rank[:, 0] == rank_ref[:, 0])) if len(rank) else 1.0,
        "ok": changed == 0,
    }


def rerank_inputs(q_cls: np.ndarray, d_cls: np.ndarray, ranks: np.ndarray) -> np.ndarray:
    """Candidate features (Q, K, F) of each query's top-K database rows."""
    return np.ascontiguousarray(d_cls[ranks])


def parity_report(
    ref_query: Embed,
    ref_database: Embed,
    ref_rerank: Callable[[np.ndarray, np.ndarray], np.ndarray],
    got_query: Embed,
    got_database: Embed,
    got_rerank: Callable[[np.ndarray, np.ndarray], np.ndarray],
    query_x: np.ndarray,
    database_x: np.ndarray,
    rtol: float | None = FP32_RTOL,
    check_ranking: bool = True,
) -> dict[str, Any]:
    """Compare two implementations of the three graphs on the same preprocessed inputs.

    Args:
        ref_*: the reference (PyTorch) functions; got_*: the ONNX Runtime ones.
        query_x: float32 (Nq, Cq, H, W) query-branch inputs; database_x: (Nd, Cd, H, W).
        rtol: output tolerance (None: report only).
        check_ranking: include the top-10 ranking in ``passed``.

    Returns:
        ``{"event_branch": {"retrieval", "classification"}, "image_branch": {...},
        "reranker": {...}, "ranking": {...}, "passed": bool, "tolerance": {...}}``.
    """
    qr_ref, qc_ref = ref_query(query_x)
    dr_ref, dc_ref = ref_database(database_x)
    qr, qc = got_query(query_x)
    dr, dc = got_database(database_x)
    ranks = top_k(qr_ref, dr_ref)
    cand = rerank_inputs(qc_ref, dc_ref, ranks)
    scores_ref = ref_rerank(np.ascontiguousarray(qc_ref), cand)
    scores = got_rerank(np.ascontiguousarray(qc_ref), cand)
    rep: dict[str, Any] = {
        "event_branch": {
            "retrieval": compare(qr_ref, qr, rtol),
            "classification": compare(qc_ref, qc, rtol),
        },
        "image_branch": {
            "retrieval": compare(dr_ref, dr, rtol),
            "classification": compare(dc_ref, dc, rtol),
        },
        "reranker": compare(scores_ref, scores, rtol),
        "ranking": ranking_check(qr_ref, dr_ref, qr, dr),
        "n_query": len(query_x),
        "n_database": len(database_x),
        "tolerance": {"rtol": rtol, "tie_eps": TIE_EPS, "top_k": TOP_K},
    }
    if rtol is not None:
        oks = [v["ok"] for b in ("event_branch", "image_branch") for v in rep[b].values()]
        oks.append(rep["reranker"]["ok"])
        if check_ranking:
            oks.append(rep["ranking"]["ok"])
        rep["passed"] = bool(all(oks))
    return rep


def failures(rep: dict[str, Any]) -> list[str]:
    """Human-readable list of what failed in a :func:`parity_report`."""
    out = []
    for b in ("event_branch", "image_branch"):
        for name, v in rep[b].items():
            if not v.get("ok", True):
                out.append(
                    f"{b}.{name} max rel error {v['max_rel']:.2e} > {rep['tolerance']['rtol']}"
                )
    if not rep["reranker"].get("ok", True):
        out.append(f"reranker max rel error {rep['reranker']['max_rel']:.2e}")
    if not rep["ranking"]["ok"]:
        r = rep["ranking"]
        out.append(
            f"top-{r['k']} ranking changed for {r['n_changed']} queries ({r['first_change']})"
        )
    return out


def recall_at_1(
    q_retr: np.ndarray, q_latlon: np.ndarray, d_retr: np.ndarray, d_latlon: np.ndarray
) -> dict[str, Any]:
    """Retrieval-only Recall@1 within the paper's 35 m (Sec. IV-C), with
    :mod:`evpr.core.recall`; queries without any database sample within the radius are
    excluded (and counted)."""
    from evpr.core.geo import MATCH_RADIUS_M
    from evpr.core.recall import rank_by_distance, recall_at_n

    r = recall_at_n(rank_by_distance(q_retr, d_retr, 1), q_latlon, d_latlon, ns=(1,))
    return {
        "recall_at_1": float(r["recall"][1]),
        "n_queries": int(r["n_queries"]),
        "n_unanswerable": int(r["n_unanswerable"]),
        "radius_m": float(MATCH_RADIUS_M),
    }
