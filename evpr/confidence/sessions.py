"""Sequence examples: sessions over a ranked split, on the map, entering it, and kidnapped.

Per traverse, one session on the whole database in time order; per half of the query stretch,
one against the database without it, that half's queries (off the map) first, then the others
(the robot enters the map, or is carried from its end to its start); and, on the whole
database, the :data:`KIDNAPS` (the robot carried along the route between two queries). Each
answer is labelled right when the sequence estimate lies within 35 m of the query's GPS.
"""

from __future__ import annotations

import numpy as np

from evpr.confidence.features import SEQUENCE, session_features
from evpr.confidence.location import estimate_location
from evpr.confidence.ranked import (
    LEFT_OUT,
    Database,
    Policy,
    RankedSplit,
    at_the_edge,
    positions,
    query_halves,
)
from evpr.core.geo import MATCH_RADIUS_M, distance_m
from evpr.core.scoring import fused_costs
from evpr.sequence import Observation, SequenceParams, rank_last

#: Sequence lengths the sequence calibrators are fitted over (the demo's 5, the service's 10).
SEQUENCE_LENGTHS = (5, 10)
#: Kidnaps of a session on the whole database: it runs to ``a`` of the stretch (in time), then
#: continues from ``b`` (the robot carried along the route between two queries).
KIDNAPS = ((0.5, 0.0), (0.3, 0.8), (0.8, 0.3))


def kidnapped_rows(by_time: list[int], a: float, b: float, length: int) -> tuple[list[int], int]:
    """``(rows, cut)``: the queries ``by_time`` up to ``a`` of them, then from ``b`` on; ``cut``
    is where the jump lands (rows empty when too short a run comes before it)."""
    q = len(by_time)
    cut, start = int(a * q), int(b * q)
    if cut < length or start >= q:
        return [], cut
    return by_time[:cut] + by_time[start:], cut


def sequence_costs_of(sp: RankedSplit, policy: Policy, fused: bool) -> np.ndarray:
    """(Q, S) costs: squared distances, or fused ``d + lambda * e - logit / w`` (the service's
    sessions when they re-rank)."""
    if not fused:
        return np.asarray(sp.sq_dist, dtype=np.float64)
    return fused_costs(sp.logits, sp.sq_dist, policy.distance_weight, sp.edge, policy.edge_weight)


def _session_times(t_s: np.ndarray) -> np.ndarray:
    """Query times of a session in the order given, made increasing: a step back in time (a
    session that jumps along the route) takes the median forward step instead."""
    t = np.asarray(t_s, dtype=np.float64)
    if len(t) < 2:
        return t
    step = np.diff(t)
    forward = step[step > 0]
    typical = float(np.median(forward)) if len(forward) else 1.0
    return t[0] + np.concatenate([[0.0], np.cumsum(np.where(step > 0, step, typical))])


def run_session(
    sp: RankedSplit,
    db: Database,
    rows: list[int],
    cost: np.ndarray,
    length: int,
    method: str,
    params: SequenceParams = SequenceParams(),
    left_out: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One session: queries ``rows`` of ``sp`` in that order, each matched over its last
    ``length`` (the database without half ``left_out``, if given); ``(features (N,
    len(SEQUENCE)), right (N,))`` of each answer (N <= len(rows): queries with fewer than 2 candidates are skipped)."""
    t_s = _session_times(sp.query_t_s[np.asarray(rows, dtype=np.int64)])
    obs: list[Observation] = []
    feats, right = [], []
    for i, t in zip(rows, t_s, strict=True):
        pos = positions(sp, i, db, left_out)
        if len(pos) < 2:
            continue
        ids = sp.ranked[i, pos]
        ll = db.latlon[ids]
        obs.append(
            Observation(
                t_s=float(t),
                ids=ids,
                latlon=ll,
                cost=cost[i, pos],
                positions=db.route_pos[ids],
                routes=np.zeros(len(ids), np.int64),
            )  # fmt: skip
        )
        hist = obs[-length:]
        order, prob = rank_last(hist, params, method)
        feats.append(session_features(hist, prob, params, method))
        est = estimate_location(ll[order, 0], ll[order, 1], prob[order])
        right.append(distance_m(est["lat"], est["lon"], *sp.query_latlon[i]) <= MATCH_RADIUS_M)
    return np.array(feats).reshape(-1, len(SEQUENCE)), np.array(right, bool)


def sequence_examples(
    splits: list[RankedSplit],
    db: Database,
    policy: Policy,
    method: str,
    fused: bool,
    params: SequenceParams = SequenceParams(),
    lengths: tuple[int, ...] = SEQUENCE_LENGTHS,
    kidnaps: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(features (N, len(SEQUENCE)), right (N,), off_map (N,))`` of sequence answers: per
    traverse one
    session on the whole database in time order, and per half one against the database
    without it, that half's queries (off the map) first, then the others; answers between
    one and two radii from the kept images (the map's edge) are not examples."""
    feats, right, off = [], [], []
    for sp in splits:
        cost = sequence_costs_of(sp, policy, fused)
        q_half = query_halves(sp, db)
        by_time = [int(i) for i in np.argsort(sp.query_t_s, kind="stable")]
        for left_out in LEFT_OUT:
            rows = by_time
            if left_out is not None:
                rows = [i for i in by_time if q_half[i] == left_out]
                rows += [i for i in by_time if q_half[i] != left_out]
            kept = [i for i in rows if len(positions(sp, i, db, left_out)) >= 2]
            is_off = np.array(
                [left_out is not None and q_half[i] == left_out for i in kept], dtype=bool
            )
            # the session runs through the map's edge; its answers there are not examples
            use = np.ones(len(kept), bool)
            if left_out is not None:
                use = ~at_the_edge(sp, db, left_out)[np.asarray(kept, dtype=np.int64)]
            for length in lengths:
                x, y = run_session(sp, db, rows, cost, length, method, params, left_out)
                feats.append(x[use])
                right.append(y[use])
                off.append(is_off[use])
        for length in lengths if kidnaps else ():
            for a, b in KIDNAPS:  # on the map: every answer an example
                rows, _ = kidnapped_rows(by_time, a, b, length)
                if rows:
                    x, y = run_session(sp, db, rows, cost, length, method, params)
                    feats.append(x)
                    right.append(y)
                    off.append(np.zeros(len(y), bool))
    if not feats:
        return np.zeros((0, len(SEQUENCE))), np.zeros(0, bool), np.zeros(0, bool)
    return np.concatenate(feats), np.concatenate(right), np.concatenate(off)
