"""How re-ranked candidates are ordered: the paper's classifier order, or a fused score.

Numpy only: training, evaluation and the service (which never imports torch) share it.

- ``distance_weight = 0``: the paper's order (Ji et al., Sec. III-F, "Inference"): the top-K
  retrieved candidates sorted by the classifier's similarity logit, best first.
- ``distance_weight = w > 0``: a fused score ``logit - w * d``, with ``d`` the squared L2
  distance of the retrieval descriptors (what FAISS returns; ``2 - 2 cos`` for the unit
  NetVLAD descriptors, so in [0, 4]). Not in the paper: an option for a classifier that ranks
  well but not better than the descriptor on its own; ``w`` is chosen on val
  (:func:`choose_fusion`, docs/training.md).

Ties keep the retrieval order (stable sorts).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

#: Fused-score weights tried on val (0 is the paper's pure classifier order).
DISTANCE_WEIGHTS: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0)


def fused_scores(logits: np.ndarray, sq_dist: np.ndarray, distance_weight: float) -> np.ndarray:
    """``logits - distance_weight * sq_dist`` (float64, same shape); higher = better."""
    s = np.asarray(logits, dtype=np.float64)
    if distance_weight:
        s = s - float(distance_weight) * np.asarray(sq_dist, dtype=np.float64)
    return s


def rerank_order(logits: np.ndarray, sq_dist: np.ndarray, distance_weight: float) -> np.ndarray:
    """Positions that sort candidates best first: ``argsort(-fused)``, stable, along the last
    axis. ``logits``/``sq_dist``: (..., K) in retrieval order."""
    return np.argsort(-fused_scores(logits, sq_dist, distance_weight), axis=-1, kind="stable")


def candidate_sq_distances(
    query: np.ndarray, database: np.ndarray, candidates: np.ndarray
) -> np.ndarray:
    """float32 (Q, K) squared L2 distances of each query's candidates: ``query`` (Q, D),
    ``database`` (M, D), ``candidates`` int (Q, K) rows of ``database``."""
    diff = np.asarray(query, np.float32)[:, None, :] - np.asarray(database, np.float32)[candidates]
    return np.einsum("qkd,qkd->qk", diff, diff).astype(np.float32)


def reorder_top(
    ranked: np.ndarray, logits: np.ndarray, sq_dist: np.ndarray, distance_weight: float
) -> np.ndarray:
    """``ranked`` (Q, L) with its first K = ``logits.shape[1]`` re-ordered by
    :func:`rerank_order` (``sq_dist``: (Q, >= K) in ranked order), the rest unchanged."""
    k = logits.shape[1]
    order = rerank_order(logits, np.asarray(sq_dist)[:, :k], distance_weight)
    top = np.take_along_axis(np.asarray(ranked)[:, :k], order, axis=1)
    return np.concatenate([top, np.asarray(ranked)[:, k:]], axis=1)


def choose_fusion(
    r1: Callable[[int, float], float],
    depths: Sequence[int],
    weights: Sequence[float] = DISTANCE_WEIGHTS,
    baseline: float = 0.0,
) -> dict:
    """The (depth, weight) with the best Recall@1 ``r1(depth, weight)`` on val.

    Ties prefer the smaller weight (the paper's order first), then the shallower depth. Returns
    ``{"depth", "distance_weight", "r1", "gain" (r1 - baseline), "table": {weight: {depth:
    r1}}}`` with string keys (JSON).
    """
    weights = [float(w) for w in weights]
    depths = [int(k) for k in depths]
    table = {str(w): {str(k): float(r1(k, w)) for k in depths} for w in weights}
    best = min(
        ((w, k) for w in weights for k in depths),
        key=lambda wk: (-table[str(wk[0])][str(wk[1])], wk[0], wk[1]),
    )
    w, k = best
    top = table[str(w)][str(k)]
    return {"depth": k, "distance_weight": w, "r1": top, "gain": top - baseline, "table": table}
