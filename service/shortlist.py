"""The re-ranking of one request's shortlist (:mod:`service.pipeline`): the classifier's
logits and the edge costs of its candidates, the order served, the answer's matches and
location, and its ``p_correct`` with the fix decision (:mod:`evpr.confidence`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evpr.confidence import burst_features, competitor, estimate_location, match_weights
from evpr.confidence.calibrator import sigmoid
from evpr.confidence.features import SHORTLIST
from evpr.confidence.served import fix_decision
from evpr.core.geo import MATCH_RADIUS_M
from evpr.core.scoring import rerank_order
from evpr.events.edges import edge_costs, frame_edges
from service.resources import Resources
from service.schemas import LocalizeOptions


@dataclass
class ScoredShortlist:
    """Re-rank scores of a shortlist (S candidates, retrieval order): logits and edge costs
    of the first ``n`` (NaN beyond), the classification features of the windows and their
    edge maps (to score more on demand)."""

    logits: np.ndarray  # float64 (S,)
    edge: np.ndarray | None  # float64 (S,) or None: no edge check
    cls: np.ndarray  # (W, F)
    q_edges: np.ndarray | None  # bool (W, h, w)
    n: int


def score_rows(res: Resources, sc: ScoredShortlist, ids: np.ndarray, rows: slice) -> None:
    """Fill ``sc``'s logits (the mean over the windows) and edge costs at ``rows``."""
    cand = res.index.cls_features(ids[rows])
    sc.logits[rows] = np.mean(
        [np.asarray(res.models.rerank(c, cand), dtype=np.float64) for c in sc.cls], axis=0
    )
    if sc.edge is not None:
        cfg = res.models.edge_config
        sc.edge[rows] = edge_costs(sc.q_edges, res.index.edges(ids[rows]), cfg)


def score_shortlist(
    res: Resources,
    frames: np.ndarray,
    cls: np.ndarray,
    ids: np.ndarray,
    n: int,
    distance_weight: float,
    edge_weight: float,
) -> ScoredShortlist:
    """The classifier's logits and (with an edge weight, a fused weight and an index whose
    edge maps fit) the edge costs of the first ``n`` of the shortlist ``ids``."""
    s = len(ids)
    with_edges = edge_weight > 0 and distance_weight > 0 and res.edges
    q_edges = None
    if with_edges:
        cfg = res.models.edge_config
        q_edges = np.stack([frame_edges(f, cfg) for f in frames])  # one per window
    sc = ScoredShortlist(
        np.full(s, np.nan), np.full(s, np.nan) if with_edges else None, cls, q_edges, n
    )
    if n:
        score_rows(res, sc, ids, slice(0, n))
    return sc


def answer_matches(
    res: Resources,
    ids: np.ndarray,
    dist: np.ndarray,
    sc: ScoredShortlist,
    rows: np.ndarray,
    rerank: bool,
) -> list[dict]:
    """The answer's ``matches``: ``ids`` and ``dist`` of the shortlist ``rows`` (served order)."""
    scores = sigmoid(sc.logits[rows]) if rerank else None
    edge = sc.edge[rows] if rerank and sc.edge is not None else None
    out = []
    for rank, (d, m) in enumerate(zip(dist, res.index.metadata(ids), strict=True), start=1):
        out.append(
            {
                "rank": rank,
                "id": str(m["id"]),
                "lat": float(m["lat"]),
                "lon": float(m["lon"]),
                "timestamp": m.get("timestamp"),
                "path": m.get("path"),
                "retrieval_distance": float(d),
                "rerank_score": float(scores[rank - 1]) if scores is not None else None,
                "edge_cost": float(edge[rank - 1]) if edge is not None else None,
            }
        )
    return out


def burst_p_correct(
    res: Resources,
    sc: ScoredShortlist,
    dist: np.ndarray,
    ids: np.ndarray,
    k: int,
    answer: int,
    distance_weight: float,
    edge_weight: float,
    opts: LocalizeOptions,
) -> dict:
    """:func:`fix_decision` of the answer, its ``p_correct`` from the model's calibrator of
    the order served (:mod:`evpr.confidence`), scoring the far competitor of the
    distance-ratio test when the re-ranked candidates hold none; ``answer``: the shortlist
    position of the served first answer."""
    ew = edge_weight if sc.edge is not None else 0.0
    cal, why = res.models.calibration.burst(bool(opts.rerank), k, distance_weight, ew)
    if cal is None:
        return fix_decision(None, None, why)
    ids, dist = ids[:SHORTLIST], dist[:SHORTLIST]  # what the features read
    latlon = res.index.locations()[ids]
    logits = edge = None
    if opts.rerank:
        j = competitor(latlon, answer, k, MATCH_RADIUS_M)
        if j is not None and not np.isfinite(sc.logits[j]):
            score_rows(res, sc, ids, slice(j, j + 1))
        logits, edge = sc.logits, sc.edge
    x = burst_features(
        latlon, dist, logits, depth=k, distance_weight=distance_weight, edge=edge, edge_weight=ew
    )
    threshold = opts.fix_threshold if opts.fix_threshold is not None else cal.threshold
    return fix_decision(cal.predict(x), threshold, None)


def served_order(
    scored, short_dist: np.ndarray, k: int, distance_weight: float, edge_weight: float
) -> np.ndarray:
    """Positions of the shortlist in the order served: its first ``k`` re-ranked
    (:func:`evpr.core.scoring.rerank_order`; ``k = 0``: the retrieval order), then the rest."""
    n = len(short_dist)
    if not k:
        return np.arange(n)
    order = rerank_order(
        scored.logits[:k], short_dist[:k], distance_weight,
        None if scored.edge is None else scored.edge[:k], edge_weight,
    )  # fmt: skip
    return np.concatenate([order, np.arange(k, n)])


def top_matches(
    res: Resources,
    short_ids: np.ndarray,
    short_dist: np.ndarray,
    scored: ScoredShortlist,
    top: np.ndarray,
    opts: LocalizeOptions,
) -> tuple[list[dict], dict]:
    """The served matches (shortlist rows ``top``, in the served order) and the location
    estimate from them (:func:`evpr.confidence.location.estimate_location`)."""
    matches = answer_matches(res, short_ids[top], short_dist[top], scored, top, bool(opts.rerank))
    prob = sigmoid(scored.logits[top]) if opts.rerank else None
    weights, evidence = match_weights(short_dist[top], prob)
    lat = np.array([m["lat"] for m in matches])
    lon = np.array([m["lon"] for m in matches])
    return matches, estimate_location(lat, lon, weights, evidence)
