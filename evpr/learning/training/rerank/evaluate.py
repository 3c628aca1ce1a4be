"""Validation of the re-ranker stage: the hybrid's Recall@1 gain over retrieval on val.

The retrieval side is frozen, so the val ranking (database = val images of the database
traverse, queries = val inputs of every traverse; Ji et al., Sec. IV-B, on val) is computed
once, and so are the edge check's costs of its candidates (:mod:`evpr.events.edges`); each
validation only re-embeds the classification features from the cached head inputs and
re-scores the top ``max(depths)`` candidates. Every (depth, distance weight, edge weight) is
scored (:func:`evpr.core.scoring.choose_fusion`): weight 0 is the paper's classifier order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from evpr.core.geo import latlon_of, pairwise_m
from evpr.core.recall import DEFAULT_NS, rank_by_distance, recall_at_n
from evpr.core.scoring import candidate_sq_distances, choose_fusion, reorder_top, rerank_order
from evpr.events.edges import EdgeConfig, shortlist_edge_costs
from evpr.learning.training.rerank.features import FeatureCache
from evpr.learning.training.rerank.shortlists import near_far_auc


@dataclass
class ValSet:
    """The frozen val ranking: per traverse, query rows, ranking and squared distances."""

    db: FeatureCache
    queries: FeatureCache
    rows: dict[str, np.ndarray]  # traverse -> rows of ``queries``
    ranked: dict[str, np.ndarray]  # traverse -> int64 (Q_t, L) database rows
    sq_dist: dict[str, np.ndarray]  # traverse -> float32 (Q_t, L)
    gt: dict[str, np.ndarray]  # traverse -> bool (Q_t, M) within the radius
    radius_m: float
    edge: dict[str, np.ndarray] | None = None  # traverse -> float32 (Q_t, L) edge costs (px)

    @classmethod
    def build(
        cls,
        db: FeatureCache,
        queries: FeatureCache,
        radius_m: float,
        edges: tuple[np.ndarray, np.ndarray] | None = None,
        edge_config: EdgeConfig = EdgeConfig(),
    ) -> ValSet:
        """``edges``: the edge-check maps (queries bool (Q, h, w), database bool (M, h, w)), in
        the caches' sample order, or None (no edge check: an event-to-image model only)."""
        L = min(max(DEFAULT_NS), len(db))
        trav = np.array([s.traverse for s in queries.samples])
        rows, ranked, sq, gt = {}, {}, {}, {}
        db_ll = latlon_of(db.samples)
        for t in dict.fromkeys(trav.tolist()):
            r = np.flatnonzero(trav == t)
            rk = rank_by_distance(queries.desc[r], db.desc, L)
            rows[t], ranked[t] = r, rk
            sq[t] = candidate_sq_distances(queries.desc[r], db.desc, rk)
            gt[t] = pairwise_m(latlon_of([queries.samples[i] for i in r]), db_ll) <= radius_m
        edge = None
        if edges is not None:
            q_edges, db_edges = edges
            edge = {
                t: shortlist_edge_costs(q_edges[r], db_edges, ranked[t], edge_config)
                for t, r in rows.items()
            }
        return cls(db, queries, rows, ranked, sq, gt, radius_m, edge)


@torch.no_grad()
def head_features(
    head: torch.nn.Module, cache: FeatureCache, device: torch.device, batch_size: int = 256
) -> torch.Tensor:
    """Eval-mode classification features (N, F) of the view-0 maps of ``cache``."""
    was = head.training
    head.eval()
    out = [
        head(cache.get(np.arange(i, min(i + batch_size, len(cache)))).to(device))
        for i in range(0, len(cache), batch_size)
    ]
    head.train(was)
    return torch.cat(out) if out else torch.zeros(0, 1, device=device)


@torch.no_grad()
def shortlist_logits(
    reranker: torch.nn.Module, q_cls: torch.Tensor, d_cls: torch.Tensor, cand: np.ndarray
) -> np.ndarray:
    """float32 (Q, K) logits of each query's candidates ``cand`` (Q, K) (rows of ``d_cls``)."""
    was = reranker.training
    reranker.eval()
    out = []
    for i in range(0, len(cand), 256):
        c = d_cls[torch.from_numpy(cand[i : i + 256]).to(d_cls.device)]
        out.append(reranker(q_cls[i : i + 256], c).float().cpu().numpy())
    reranker.train(was)
    return np.concatenate(out) if out else np.zeros(cand.shape, np.float32)


def _r1(ranked: np.ndarray, order: np.ndarray, gt: np.ndarray) -> float:
    """Recall@1 after re-ordering the first ``order.shape[1]`` of ``ranked``."""
    ok = gt.any(axis=1)
    if not ok.any():
        return float("nan")
    top = ranked[np.arange(len(ranked)), order[:, 0]]
    return float(gt[np.arange(len(ranked)), top][ok].mean())


def validate_rerank(
    q_head: torch.nn.Module,
    d_head: torch.nn.Module,
    reranker: torch.nn.Module,
    val: ValSet,
    device: torch.device,
    depths: Sequence[int],
    weights: Sequence[float],
    edge_weights: Sequence[float] = (0.0,),
) -> dict[str, Any]:
    """Recall@1 of retrieval and of every (depth, weight, edge weight) re-ranking on val, and
    the choice (edge weights > 0 only where ``val`` has edge costs).

    Returns ``{"mean_r1" (retrieval), "hybrid_r1_by_k" (classifier order, weight 0),
    "fusion" (:func:`choose_fusion`: depth, distance_weight, edge_weight, r1, gain, table),
    "best_rerank_k", "rerank_distance_weight", "rerank_edge_weight", "rerank_gain",
    "rerank_helps", "val_auc", "retrieval" / "hybrid" (per traverse Recall@N at the chosen
    depth and weights), "chance"}``.
    """
    if val.edge is None:
        edge_weights = (0.0,)
    q_cls = head_features(q_head, val.queries, device)
    d_cls = head_features(d_head, val.db, device)
    db_ll = latlon_of(val.db.samples)
    depths = sorted({min(int(k), len(val.db)) for k in depths})
    kmax = max(depths)
    logits, labels = {}, []
    for t, rows in val.rows.items():
        rk = val.ranked[t][:, :kmax]
        logits[t] = shortlist_logits(reranker, q_cls[torch.from_numpy(rows).to(device)], d_cls, rk)
        labels.append((logits[t], np.take_along_axis(val.gt[t], rk, axis=1)))

    def edge(t: str, k: int) -> np.ndarray | None:
        return None if val.edge is None else val.edge[t][:, :k]

    def r1(k: int, w: float, e: float) -> float:
        v = []
        for t in val.rows:
            o = rerank_order(logits[t][:, :k], val.sq_dist[t][:, :k], w, edge(t, k), e)
            v.append(_r1(val.ranked[t], o, val.gt[t]))
        return float(np.nanmean(v))

    first = {t: np.zeros((len(r), 1), np.int64) for t, r in val.rows.items()}
    base = float(np.nanmean([_r1(val.ranked[t], first[t], val.gt[t]) for t in val.rows]))
    choice = choose_fusion(r1, depths, weights, baseline=base, edge_weights=edge_weights)
    res: dict[str, Any] = {"retrieval": {}, "hybrid": {}}
    k, w, e = choice["depth"], choice["distance_weight"], choice["edge_weight"]
    for t, rows in val.rows.items():
        q_ll = latlon_of([val.queries.samples[i] for i in rows])
        rk = val.ranked[t]
        hy = reorder_top(rk, logits[t][:, :k], val.sq_dist[t], w, edge(t, k), e)
        for name, ranking in (("retrieval", rk), ("hybrid", hy)):
            r = recall_at_n(ranking, q_ll, db_ll, DEFAULT_NS, val.radius_m)
            r["recall"] = {str(n): v for n, v in r["recall"].items()}
            res[name][t] = r
    s = np.concatenate([x.ravel() for x, _ in labels])
    y = np.concatenate([y.ravel() for _, y in labels])
    chance = [r["chance"] for r in res["retrieval"].values() if r["n_queries"]]
    pure = choice["table"][str(0.0)]  # the paper's classifier order, per depth
    res.update(
        {
            "mean_r1": base,
            "hybrid_r1_by_k": dict(pure),
            "mean_hybrid_r1": pure.get(str(min(10, kmax)), pure[str(kmax)]),
            "fusion": choice,
            "best_rerank_k": int(k),
            "rerank_distance_weight": float(w),
            "rerank_edge_weight": float(e),
            "rerank_gain": float(choice["gain"]),
            "rerank_helps": bool(choice["gain"] > 0),
            "val_auc": near_far_auc(s, y),
            "chance": float(np.mean(chance)) if chance else float("nan"),
        }
    )
    return res
