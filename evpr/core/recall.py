"""Recall@N of place retrieval, in numpy (the paper's protocol, Ji et al. Sec. IV-B).

A retrieved database sample is correct when it lies within 35 m of the query
(:data:`evpr.core.geo.MATCH_RADIUS_M`, ``d <= 35 m``). Recall@N is the fraction of queries
with at least one correct sample among their first N results. Queries without any database
sample within the radius cannot be answered; they are excluded (and counted), as in NetVLAD's
protocol and in :mod:`evpr.learning.evaluation.protocol`. The chance level is the mean fraction of the
database within the radius of a query (the Recall@1 of a blind guess).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from evpr.core.geo import MATCH_RADIUS_M, pairwise_m

#: The N of the paper's tables.
DEFAULT_NS: tuple[int, ...] = (1, 5, 10, 15, 20, 30)


def rank_by_distance(query: np.ndarray, database: np.ndarray, k: int) -> np.ndarray:
    """Exact Euclidean top-k.

    Args:
        query: float (Q, D) descriptors; database: float (M, D).
        k: list length (clipped to M).

    Returns:
        int64 (Q, min(k, M)) database indices, nearest first.
    """
    q = np.asarray(query, dtype=np.float32)
    d = np.asarray(database, dtype=np.float32)
    k = min(int(k), d.shape[0])
    if q.shape[0] == 0 or k == 0:
        return np.zeros((q.shape[0], k), dtype=np.int64)
    dist = (q * q).sum(1)[:, None] - 2.0 * q @ d.T + (d * d).sum(1)[None, :]
    if k < d.shape[0]:
        part = np.argpartition(dist, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(d.shape[0]), dist.shape).copy()
    order = np.argsort(np.take_along_axis(dist, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1).astype(np.int64)


def recall_at_n(
    ranked: np.ndarray,
    query_latlon: np.ndarray,
    db_latlon: np.ndarray,
    ns: Sequence[int] = DEFAULT_NS,
    radius_m: float = MATCH_RADIUS_M,
) -> dict[str, Any]:
    """Recall@N of ranked retrieval results.

    Args:
        ranked: int (Q, K) database indices, best first (K may be < max(ns): a shorter list
            counts what it has).
        query_latlon: (Q, 2) degrees; db_latlon: (M, 2) degrees.
        ns: the N values.
        radius_m: match radius in metres (paper: 35 m).

    Returns:
        ``{"recall": {N: value}, "chance": float, "n_queries": answerable queries,
        "n_unanswerable": int}``; recalls are NaN when no query is answerable.
    """
    ranked = np.asarray(ranked, dtype=np.int64)
    gt = pairwise_m(query_latlon, db_latlon) <= float(radius_m)  # (Q, M)
    if ranked.shape[0] != gt.shape[0]:
        raise ValueError(f"ranked has {ranked.shape[0]} rows for {gt.shape[0]} queries")
    ok = gt.any(axis=1)
    n = int(ok.sum())
    if n == 0:
        return {
            "recall": {int(k): float("nan") for k in ns},
            "chance": float("nan"),
            "n_queries": 0,
            "n_unanswerable": int(len(ok)),
        }
    hit = np.take_along_axis(gt, np.clip(ranked, 0, None), axis=1) & (ranked >= 0)
    hit = hit[ok]
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), np.iinfo(np.int64).max)
    return {
        "recall": {int(k): float(np.mean(first < k)) for k in ns},
        "chance": float(gt[ok].mean(axis=1).mean()),
        "n_queries": n,
        "n_unanswerable": int((~ok).sum()),
    }


def retrieval_recall(
    query_desc: np.ndarray,
    db_desc: np.ndarray,
    query_latlon: np.ndarray,
    db_latlon: np.ndarray,
    ns: Sequence[int] = DEFAULT_NS,
    radius_m: float = MATCH_RADIUS_M,
) -> dict[str, Any]:
    """Recall@N of nearest-descriptor retrieval (see :func:`recall_at_n` for the result)."""
    ranked = rank_by_distance(query_desc, db_desc, max(ns))
    return recall_at_n(ranked, query_latlon, db_latlon, ns, radius_m)


def rerank(ranked: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Re-order the first K of each ranked list by descending score.

    Args:
        ranked: int (Q, K') ranked indices; scores: float (Q, K) with K <= K' the scores of
            ``ranked[:, :K]`` (higher = more similar).

    Returns:
        int64 (Q, K'): the top K re-ordered by score (stable), the rest unchanged.
    """
    ranked = np.asarray(ranked, dtype=np.int64)
    k = scores.shape[1]
    order = np.argsort(-np.asarray(scores), axis=1, kind="stable")
    top = np.take_along_axis(ranked[:, :k], order, axis=1)
    return np.concatenate([top, ranked[:, k:]], axis=1)
