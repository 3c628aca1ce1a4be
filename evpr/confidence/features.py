"""What a ranked answer says about whether it is right: the calibrator's inputs (numpy only).

One implementation for training (the re-ranker stage fits on it), evaluation and the service,
so a calibrator meets at serve time the very numbers it was fitted on.

Single bursts (:func:`burst_features`), from the retrieval shortlist of one query:

- the served answer's squared descriptor distance ``d_a`` (0..4 for unit NetVLAD vectors);
- the **distance-ratio test** of VPR, as a gap: the squared distance of the best candidate more
  than two radii from the answer (a different place) minus ``d_a``;
- the share of the first :data:`SUPPORT_N` answers within the radius of the first (agreeing
  neighbours);
- re-ranked answers also: the fused score's margin over the best far candidate (in descriptor
  distance units: the fused score over the fused weight, :mod:`evpr.core.scoring`), the classifier's
  logit of the answer, and the edge check's margin (far candidate's edge cost minus the
  answer's, pixels; :mod:`evpr.events.edges`).

Sequence answers (:func:`sequence_features`): the belief's mass within the radius of the
estimate, its margin over the most believed far candidate, how many queries it rests on,
whether the last burst's own first answer agrees with it, how well the matched queries match
(``history_cost``), and the two kidnap checks: the belief of the last :data:`RECENT_N`
queries alone at the estimate, and how much worse the estimate's place fits the last burst
than its own best answer.

The radius is the paper's 35 m (Ji et al., Sec. IV-C: a match is positive within it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evpr.confidence.calibrator import sigmoid
from evpr.confidence.location import estimate_location, match_weights
from evpr.core.geo import MATCH_RADIUS_M, distance_m
from evpr.core.scoring import fused_scores, rerank_order
from evpr.sequence import Observation, SequenceParams, rank_last

#: The retrieval shortlist the features read: its first this many candidates (the service
#: searches at least this deep; the calibrators are fitted on shortlists of this length).
SHORTLIST = 30
#: Answers whose agreement with the first one is counted (the service's shortest answer).
SUPPORT_N = 5
#: A candidate this many radii from the answer is another place (the distance-ratio test).
FAR_RADII = 2.0
#: Gaps are clipped to +-this (descriptor-distance units); no far candidate at all: +GAP_CAP.
GAP_CAP = 4.0
#: Edge-cost gaps are clipped to +-this (pixels of the edge check's grid).
EDGE_CAP = 8.0

BURST_RETRIEVAL = ("distance", "distance_gap", "support")
BURST_RERANK = (*BURST_RETRIEVAL, "fused_gap", "logit", "edge_gap", "edge")
SEQUENCE = (
    "belief_logit",
    "belief_margin",
    "log_length",
    "burst_agrees",
    "history_cost",
    "recent_logit",
    "burst_gap",
)
#: Queries of the recent window whose own belief is set against the sequence's estimate.
RECENT_N = 3


def far_mask(latlon: np.ndarray, answer: int, radius_m: float = MATCH_RADIUS_M) -> np.ndarray:
    """bool (S,): the candidates more than :data:`FAR_RADII` radii from candidate ``answer``."""
    ll = np.asarray(latlon, dtype=np.float64)
    d = distance_m(ll[answer, 0], ll[answer, 1], ll[:, 0], ll[:, 1])
    return d > FAR_RADII * radius_m


def served_order(
    sq_dist: np.ndarray,
    logits: np.ndarray | None,
    depth: int,
    distance_weight: float,
    edge: np.ndarray | None,
    edge_weight: float,
) -> np.ndarray:
    """int (S,) shortlist positions in the served order: the retrieval order, or its first
    ``depth`` re-ordered by the fused score (:func:`evpr.core.scoring.rerank_order`, stable) and
    the rest after them."""
    n = len(sq_dist)
    if logits is None:
        return np.arange(n)
    k = min(int(depth), n)
    e = None if edge is None else np.asarray(edge)[:k]
    top = rerank_order(
        np.asarray(logits)[:k], np.asarray(sq_dist)[:k], distance_weight, e, edge_weight
    )
    return np.concatenate([top, np.arange(k, n)]).astype(np.int64)


def answer_estimate(
    latlon: np.ndarray,
    sq_dist: np.ndarray,
    logits: np.ndarray | None,
    order: np.ndarray,
    top_k: int,
) -> dict:
    """The service's location estimate of the served ``order``'s first ``top_k`` matches
    (:func:`evpr.confidence.location.estimate_location`; weights: the re-rank probabilities,
    else the retrieval distances)."""
    top = np.asarray(order)[: max(1, int(top_k))]
    ll = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)[top]
    prob = None if logits is None else sigmoid(np.asarray(logits, dtype=np.float64)[top])
    weights, evidence = match_weights(np.asarray(sq_dist)[top], prob)
    return estimate_location(ll[:, 0], ll[:, 1], weights, evidence)


def competitor(latlon: np.ndarray, answer: int, depth: int, radius_m: float) -> int | None:
    """Shortlist position beyond the first ``depth`` whose re-rank scores :func:`burst_features`
    needs besides those of the first ``depth``: the first far candidate of the retrieval order,
    when none of the first ``depth`` is far (None: no such need, or no far candidate)."""
    far = np.flatnonzero(far_mask(latlon, answer, radius_m))
    if not len(far) or far[0] < depth:
        return None
    return int(far[0])


def _clip(v: float, cap: float) -> float:
    return float(np.clip(v, -cap, cap))


def burst_features(
    latlon: np.ndarray,
    sq_dist: np.ndarray,
    logits: np.ndarray | None = None,
    *,
    depth: int = 0,
    distance_weight: float = 0.0,
    edge: np.ndarray | None = None,
    edge_weight: float = 0.0,
    radius_m: float = MATCH_RADIUS_M,
) -> np.ndarray:
    """The calibrator's inputs of one single-burst answer: float64 (3,) in the retrieval order
    (``logits`` None, names :data:`BURST_RETRIEVAL`), else (7,) (:data:`BURST_RERANK`).

    Args:
        latlon: (S, 2) positions of the retrieval shortlist, retrieval order, degrees (its
            first :data:`SHORTLIST` are read).
        sq_dist: (S,) their squared descriptor distances (ascending).
        logits: (S,) classifier logits, or None for the retrieval order; only the first
            ``depth`` and the :func:`competitor` need be finite (the rest may be NaN).
        depth: how many of the shortlist are re-ranked.
        distance_weight, edge_weight: the fused score's weights (:mod:`evpr.core.scoring`); with
            ``distance_weight`` 0 (the paper's order) the fused margin is the logit margin.
        edge: (S,) edge costs (px) like ``logits``, or None (no edge check: its gap is 0).
    """
    ll = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)[:SHORTLIST]
    d = np.asarray(sq_dist, dtype=np.float64)[:SHORTLIST]
    first = served_order(d, logits, depth, distance_weight, edge, edge_weight)[:SUPPORT_N]
    ans = int(first[0])
    far = far_mask(ll, ans, radius_m)
    near = distance_m(ll[ans, 0], ll[ans, 1], ll[first, 0], ll[first, 1]) <= radius_m
    share = float(np.mean(near))
    if logits is None:
        gap = _clip(d[far].min() - d[ans], GAP_CAP) if far.any() else GAP_CAP
        return np.array([d[ans], gap, share])
    lg = np.asarray(logits, dtype=np.float64)
    k = min(int(depth), len(d))
    rows = [i for i in range(k) if far[i]]
    extra = competitor(ll, ans, k, radius_m)
    if extra is not None:
        rows.append(extra)
    w = float(distance_weight)
    e = None if edge is None else np.asarray(edge, dtype=np.float64)
    idx = np.array([ans, *rows])
    s = fused_scores(lg[idx], d[idx], w, None if e is None else e[idx], edge_weight)
    scale = w if w > 0 else 1.0  # in descriptor-distance units where the score is fused
    if rows:
        best = 1 + int(np.argmax(s[1:]))
        fused_gap = _clip((s[0] - s[best]) / scale, GAP_CAP)
        dist_gap = _clip(d[idx[best]] - d[ans], GAP_CAP)
        edge_gap = _clip(e[idx[best]] - e[ans], EDGE_CAP) if e is not None else 0.0
    else:  # nothing far in the shortlist: the whole neighbourhood agrees
        fused_gap, dist_gap, edge_gap = GAP_CAP, GAP_CAP, EDGE_CAP if e is not None else 0.0
    e_ans = float(np.clip(e[ans], 0.0, EDGE_CAP)) if e is not None else 0.0
    return np.array([d[ans], dist_gap, share, fused_gap, lg[ans], edge_gap, e_ans])


def sequence_features(
    latlon: np.ndarray,
    prob: np.ndarray,
    length: int,
    cost: np.ndarray,
    history_cost: float,
    recent_prob: np.ndarray | None = None,
    radius_m: float = MATCH_RADIUS_M,
) -> np.ndarray:
    """The calibrator's inputs of one sequence answer: float64 (7,) (:data:`SEQUENCE`).

    Args:
        latlon: (S, 2) the last query's shortlist positions (its candidates).
        prob: (S,) the sequence's belief in each (sums to 1; :func:`evpr.sequence.rank_last`).
        length: queries the estimate rests on (this one included).
        cost: (S,) the last query's own costs of its candidates (its own best answer is
            their argmin: whether it agrees with the sequence is a feature, and so is how much
            worse the estimate's place fits it, ``burst_gap``: the best cost within the radius
            of the estimate minus the best of all, clipped to :data:`GAP_CAP`; right after a
            kidnap the new burst fits the old place badly).
        history_cost: the mean over the queries matched of each one's best cost (squared
            descriptor distance, or fused cost): off the map no query matches well, however
            consistently the sequence lines up (:func:`history_cost`).
        recent_prob: (S,) the belief of the last :data:`RECENT_N` queries alone in the same
            candidates (None: the sequence is no longer than that, ``prob`` itself). Its mass
            within the radius of the estimate, as log-odds, is the kidnap check: after a
            jump the recent queries agree on the new place while the long history still
            holds the old one.
    """
    ll = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)
    p = np.asarray(prob, dtype=np.float64)
    best = int(np.argmax(p))
    dist = distance_m(ll[best, 0], ll[best, 1], ll[:, 0], ll[:, 1])
    mass = float(np.clip(p[dist <= radius_m].sum(), 1e-9, 1 - 1e-9))
    far = dist > FAR_RADII * radius_m
    far_best = float(p[far].max()) if far.any() else 0.0
    margin = float(np.clip(np.log(mass) - np.log(far_best + 1e-9), -20.0, 20.0))
    c = np.asarray(cost, dtype=np.float64)
    agrees = float(dist[int(np.argmin(c))] <= radius_m)
    log_n = np.log(max(1, int(length)))
    rp = p if recent_prob is None else np.asarray(recent_prob, dtype=np.float64)
    recent = float(np.clip(rp[dist <= radius_m].sum(), 1e-9, 1 - 1e-9))
    return np.array(
        [
            np.log(mass / (1 - mass)),
            margin,
            log_n,
            agrees,
            float(history_cost),
            np.log(recent / (1 - recent)),
            _clip(c[dist <= radius_m].min() - c.min(), GAP_CAP),
        ]
    )


def recent_belief(
    history: Sequence[Observation], params: SequenceParams, method: str
) -> np.ndarray | None:
    """(S,) the belief of the last :data:`RECENT_N` of ``history`` (observations, oldest
    first) in the last one's candidates, or None when ``history`` is no longer than that."""
    if len(history) <= RECENT_N:
        return None
    return rank_last(history[-RECENT_N:], params, method)[1]


def session_features(
    history: Sequence[Observation], prob: np.ndarray, params: SequenceParams, method: str
) -> np.ndarray:
    """:func:`sequence_features` of the last of ``history`` (the observations matched, oldest
    first; ``prob``: their belief in its candidates), with the length, the history cost and the
    recent window's belief taken from ``history`` itself: one function for the service's
    sessions and the calibration's."""
    last = history[-1]
    past = history_cost([o.cost for o in history])
    recent = recent_belief(history, params, method)
    return sequence_features(last.latlon, prob, len(history), last.cost, past, recent)


def history_cost(costs: list[np.ndarray]) -> float:
    """The mean of the best cost of each query matched (``costs``: their shortlists' costs)."""
    return float(np.mean([np.min(c) for c in costs])) if costs else 0.0
