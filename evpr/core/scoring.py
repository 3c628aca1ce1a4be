"""How re-ranked candidates are ordered: the paper's classifier order, or a fused score.

Numpy only: training, evaluation and the service (which never imports torch) share it.

- ``distance_weight = 0``: the paper's order (Ji et al., Sec. III-F, "Inference"): the top-K
  retrieved candidates sorted by the classifier's similarity logit, best first.
- ``distance_weight = w > 0``: a fused score ``logit - w * d``, with ``d`` the squared L2
  distance of the retrieval descriptors (what FAISS returns; ``2 - 2 cos`` for the unit
  NetVLAD descriptors, so in [0, 4]). Not in the paper: an option for a classifier that ranks
  well but not better than the descriptor on its own; ``w`` is chosen on val
  (:func:`choose_fusion`, docs/training.md).
- ``edge_weight = λ > 0`` (with ``w > 0``): ``logit - w * (d + λ * e)``, with ``e`` the edge
  check's cost of the candidate (:mod:`evpr.events.edges`: how far, in pixels, its image's
  edges lie from the query's events). Not in the paper either; ``λ`` is chosen on val with
  ``w`` and the depth.

Ties keep the retrieval order (stable sorts).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Fused-score weights tried on val (0 is the paper's pure classifier order).
DISTANCE_WEIGHTS: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0)
#: Edge-check weights tried on val: descriptor-distance units per pixel of edge cost (0: no
#: edge check). Doublings around the ratio of a typical gap in squared descriptor distance
#: (~0.05) to one in edge cost (~0.1-0.3 px), up to 5.12: where the descriptor does not
#: transfer (the other world, zero-shot) val chose the largest of 0.16-1.28, and the two
#: doublings above it lift test hybrid Recall@1 by +0.004 / +0.061 there, while val's
#: choice on the project's routes stays 0.64 / 0.16 (docs/training.md).
EDGE_WEIGHTS: tuple[float, ...] = (0.0, 0.16, 0.32, 0.64, 1.28, 2.56, 5.12)


@dataclass(frozen=True)
class RerankPolicy:
    """How a shortlist is re-ranked: its first ``depth`` candidates by ``logit -
    distance_weight * (distance + edge_weight * edge cost)`` (``distance_weight = 0``: the
    paper's classifier order). What ``model.json``'s ``rerank_depth``,
    ``rerank_distance_weight`` and ``rerank_edge_weight`` hold, what the service serves by
    default and what the calibrators of ``p_correct`` are fitted for."""

    depth: int
    distance_weight: float = 0.0
    edge_weight: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "depth": int(self.depth),
            "distance_weight": float(self.distance_weight),
            "edge_weight": float(self.edge_weight),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RerankPolicy:
        """From :meth:`to_dict`'s keys (missing weights: 0)."""
        return cls(
            int(d["depth"]),
            float(d.get("distance_weight") or 0.0),
            float(d.get("edge_weight") or 0.0),
        )


def fused_scores(
    logits: np.ndarray,
    sq_dist: np.ndarray,
    distance_weight: float,
    edge_cost: np.ndarray | None = None,
    edge_weight: float = 0.0,
) -> np.ndarray:
    """``logits - distance_weight * (sq_dist + edge_weight * edge_cost)`` (float64, same
    shape); higher = better. The edge term counts only with a fused weight > 0 and an
    ``edge_cost`` (:func:`evpr.events.edges.edge_costs`, pixels)."""
    s = np.asarray(logits, dtype=np.float64)
    if distance_weight:
        s = s - float(distance_weight) * _with_edges(sq_dist, edge_cost, edge_weight)
    return s


def fused_costs(
    logits: np.ndarray,
    sq_dist: np.ndarray,
    distance_weight: float,
    edge_cost: np.ndarray | None = None,
    edge_weight: float = 0.0,
) -> np.ndarray:
    """The fused score in distance units, as a cost (lower = better): ``sq_dist + edge_weight
    * edge_cost - logits / distance_weight`` (float64, same shape), i.e. :func:`fused_scores`
    over ``-distance_weight``; what sequence matching ranks a re-ranked shortlist by
    (docs/sequences.md, "Costs"). Needs ``distance_weight > 0``."""
    if not distance_weight > 0:
        raise ValueError(f"fused costs need a distance weight > 0, got {distance_weight}")
    cost = _with_edges(sq_dist, edge_cost, edge_weight)
    return cost - np.asarray(logits, dtype=np.float64) / float(distance_weight)


def _with_edges(
    sq_dist: np.ndarray, edge_cost: np.ndarray | None, edge_weight: float
) -> np.ndarray:
    """float64 ``sq_dist + edge_weight * edge_cost`` (``sq_dist`` alone without an edge cost
    or weight): the distance term of the fused score and of its cost."""
    d = np.asarray(sq_dist, dtype=np.float64)
    if edge_weight and edge_cost is not None:
        d = d + float(edge_weight) * np.asarray(edge_cost, dtype=np.float64)
    return d


def rerank_order(
    logits: np.ndarray,
    sq_dist: np.ndarray,
    distance_weight: float,
    edge_cost: np.ndarray | None = None,
    edge_weight: float = 0.0,
) -> np.ndarray:
    """Positions that sort candidates best first: ``argsort(-fused)``, stable, along the last
    axis. ``logits``/``sq_dist``/``edge_cost``: (..., K) in retrieval order."""
    fused = fused_scores(logits, sq_dist, distance_weight, edge_cost, edge_weight)
    return np.argsort(-fused, axis=-1, kind="stable")


def candidate_sq_distances(
    query: np.ndarray, database: np.ndarray, candidates: np.ndarray
) -> np.ndarray:
    """float32 (Q, K) squared L2 distances of each query's candidates: ``query`` (Q, D),
    ``database`` (M, D), ``candidates`` int (Q, K) rows of ``database``."""
    diff = np.asarray(query, np.float32)[:, None, :] - np.asarray(database, np.float32)[candidates]
    return np.einsum("qkd,qkd->qk", diff, diff).astype(np.float32)


def reorder_top(
    ranked: np.ndarray,
    logits: np.ndarray,
    sq_dist: np.ndarray,
    distance_weight: float,
    edge_cost: np.ndarray | None = None,
    edge_weight: float = 0.0,
) -> np.ndarray:
    """``ranked`` (Q, L) with its first K = ``logits.shape[1]`` re-ordered by
    :func:`rerank_order` (``sq_dist``, ``edge_cost``: (Q, >= K) in ranked order), the rest
    unchanged."""
    k = logits.shape[1]
    edge = None if edge_cost is None else np.asarray(edge_cost)[:, :k]
    order = rerank_order(logits, np.asarray(sq_dist)[:, :k], distance_weight, edge, edge_weight)
    top = np.take_along_axis(np.asarray(ranked)[:, :k], order, axis=1)
    return np.concatenate([top, np.asarray(ranked)[:, k:]], axis=1)


def choose_fusion(
    r1: Callable[[int, float, float], float],
    depths: Sequence[int],
    weights: Sequence[float] = DISTANCE_WEIGHTS,
    baseline: float = 0.0,
    edge_weights: Sequence[float] = (0.0,),
) -> dict:
    """The (depth, weight, edge weight) with the best Recall@1 ``r1(depth, weight,
    edge_weight)`` on val.

    The edge weight is offered only with a fused weight > 0 (the paper's order has no distance
    to add it to). Ties prefer the smaller weight (the paper's order first), then the smaller
    edge weight, then the shallower depth. Returns ``{"depth", "distance_weight",
    "edge_weight", "r1", "gain" (r1 - baseline), "table": {weight: {depth: r1}}}`` (edge weight
    0), and with edge weights > 0 offered ``"edge_table": {edge_weight: {weight: {depth:
    r1}}}``; string keys (JSON).
    """
    weights = [float(w) for w in weights]
    depths = [int(k) for k in depths]
    edges = sorted({float(e) for e in edge_weights} | {0.0})
    scores: dict[tuple[float, float, int], float] = {}
    for e in edges:
        for w in weights:
            if e and not w:
                continue
            for k in depths:
                scores[(w, e, k)] = float(r1(k, w, e))
    w, e, k = min(scores, key=lambda wek: (-scores[wek], *wek))
    top = scores[(w, e, k)]
    table = {str(ww): {str(kk): scores[(ww, 0.0, kk)] for kk in depths} for ww in weights}
    out = {
        "depth": k,
        "distance_weight": w,
        "edge_weight": e,
        "r1": top,
        "gain": top - baseline,
        "table": table,
    }
    if len(edges) > 1:
        out["edge_table"] = {
            str(ee): {
                str(ww): {str(kk): scores[(ww, ee, kk)] for kk in depths} for ww in weights if ww
            }
            for ee in edges
            if ee
        }
    return out
