"""Fit the calibrators of ``model.json`` from rankings of one split's queries (numpy only).

The data (docs/confidence.md, "How it is fitted"): a :class:`Database` (in the re-ranker
stage: the daytime train and val images, the map a robot would hold around the val stretch)
and every traverse's queries of the val stretch, twice:

- **on the map**: each query against the whole database;
- **off the map**: each query against the database without the half of the query stretch it
  lies in (those images left out, the queries not), so the right place is missing and any
  answer is wrong, except near the border, which GPS labels as it is.

Single bursts are labelled right when the estimate (:func:`~evpr.confidence.features.
answer_estimate`) lies within 35 m of the query's GPS. Sequences run one session per
traverse on the whole database, and per half one without it: the off-map queries first, then
the rest of the stretch (the robot enters the map, or is carried from its end to its start);
the sequence estimate is labelled the same way. Nothing here looks at the test split.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from evpr.confidence.calibrator import TARGET_PRECISION, fit_with_threshold
from evpr.confidence.features import (
    BURST_RERANK,
    BURST_RETRIEVAL,
    FAR_RADII,
    SEQUENCE,
    SHORTLIST,
    answer_estimate,
    burst_features,
    history_cost,
    recent_belief,
    sequence_features,
    served_order,
)
from evpr.confidence.location import estimate_location
from evpr.confidence.product import fit_product_with_threshold
from evpr.datasets.geo import MATCH_RADIUS_M, distance_m
from evpr.scoring import RerankPolicy, fused_costs
from evpr.sequence import Observation, SequenceParams, rank_last

#: Sequence lengths the sequence calibrators are fitted over (the demo's 5, the service's 10).
SEQUENCE_LENGTHS = (5, 10)
#: How deep rankings are made: the database without a half still fills a shortlist.
RANKED_DEPTH = 3 * SHORTLIST
#: Matches pooled into a single burst's estimate (the service's default ``top_k``).
TOP_K = 10
#: The share of the weight (of the fit and of the threshold's precision) the off-map examples
#: carry: the prior that an answer comes from off the map. Half the examples are off the map;
#: at their full weight a single burst's p_correct is under-confident on the map (demo route:
#: ECE 0.19 at 1/2, 0.08 at 1/5; docs/confidence.md).
OFF_MAP_SHARE = 0.2
#: The sequence calibrator's two factors (:mod:`evpr.confidence.product`), whether the robot
#: is on the map at all and whether the estimate is the right place of it, each read every
#: feature: splitting them (history cost and burst gap for the first, the belief for the
#: second) gave 2-6x the off-map false fixes on the whole route (docs/confidence.md).
SEQUENCE_ON_MAP = SEQUENCE
SEQUENCE_PLACE = SEQUENCE


@dataclass
class RankedSplit:
    """One traverse's queries ranked against a database, all shortlist-shaped (Q, S).

    ``ranked`` holds database rows; ``logits`` and ``edge`` may be NaN beyond what was scored.
    """

    query_latlon: np.ndarray  # (Q, 2)
    query_t_s: np.ndarray  # (Q,)
    ranked: np.ndarray  # int (Q, S)
    sq_dist: np.ndarray  # (Q, S)
    logits: np.ndarray | None  # (Q, S)
    edge: np.ndarray | None  # (Q, S)


@dataclass(frozen=True)
class Database:
    """The images queries are ranked against: positions, route order, and which images leave
    together for the off-map examples (``group`` 0 / 1: the two halves of the query stretch;
    -1: always kept)."""

    latlon: np.ndarray  # float64 (M, 2)
    route_pos: np.ndarray  # float64 (M,) positions along the route (SeqSLAM)
    group: np.ndarray  # int (M,)

    def size(self, left_out: int | None = None) -> int:
        """Images in the database (without the group ``left_out``)."""
        return int(len(self.group) if left_out is None else (self.group != left_out).sum())

    @classmethod
    def of_stretch(cls, latlon: np.ndarray, route_pos: np.ndarray | None = None) -> Database:
        """A database that is the query stretch itself, in route order: its halves leave."""
        ll = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)
        m = len(ll)
        pos = np.arange(m, dtype=np.float64) if route_pos is None else np.asarray(route_pos, float)
        return cls(ll, pos, (np.arange(m) >= m // 2).astype(np.int64))

    @classmethod
    def around_stretch(
        cls, latlon: np.ndarray, route_pos: np.ndarray, in_stretch: np.ndarray
    ) -> Database:
        """A database holding the query stretch (``in_stretch``) and more of the route: the
        stretch's halves (in route order) leave, the rest stays."""
        pos = np.asarray(route_pos, dtype=np.float64)
        inside = np.flatnonzero(in_stretch)
        group = np.full(len(pos), -1, np.int64)
        ranks = np.argsort(np.argsort(pos[inside], kind="stable"), kind="stable")
        group[inside] = (ranks >= len(inside) // 2).astype(np.int64)
        return cls(np.asarray(latlon, dtype=np.float64).reshape(-1, 2), pos, group)


#: The served re-ranking the calibrators are fitted for (one type: :class:`evpr.scoring.RerankPolicy`).
Policy = RerankPolicy


def _query_halves(sp: RankedSplit, db: Database) -> np.ndarray:
    """int (Q,) the half of the query stretch each query lies in (its nearest stretch image's)."""
    inside = np.flatnonzero(db.group >= 0)
    ql, dl = sp.query_latlon, db.latlon[inside]
    d = distance_m(ql[:, None, 0], ql[:, None, 1], dl[None, :, 0], dl[None, :, 1])
    return db.group[inside][np.argmin(d, axis=1)]


def _positions(sp: RankedSplit, i: int, db: Database, left_out: int | None) -> np.ndarray:
    """The first :data:`SHORTLIST` positions of query ``i``'s ranking whose images the
    database keeps (all, or all but the half ``left_out``): its shortlist against that
    database, as the service would retrieve it (rankings are :data:`RANKED_DEPTH` deep so
    that one without a half still holds a full shortlist)."""
    if left_out is None:
        return np.arange(min(SHORTLIST, sp.ranked.shape[1]))
    return np.flatnonzero(db.group[sp.ranked[i]] != left_out)[:SHORTLIST]


#: The databases each query meets: the whole one, then without either half.
LEFT_OUT = (None, 0, 1)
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


def _at_the_edge(sp: RankedSplit, db: Database, left_out: int) -> np.ndarray:
    """bool (Q,): queries between one and two radii from the nearest image the database keeps
    without the half ``left_out``: neither on the map nor clearly off it (an answer at the
    map's edge 40 m away is a near miss, not a look-alike), left out of the examples."""
    kept = db.latlon[db.group != left_out]
    ql = sp.query_latlon
    d = distance_m(ql[:, None, 0], ql[:, None, 1], kept[None, :, 0], kept[None, :, 1]).min(1)
    return (d > MATCH_RADIUS_M) & (d <= FAR_RADII * MATCH_RADIUS_M)


def burst_examples(
    splits: list[RankedSplit], db: Database, policy: Policy, rerank: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(features (N, F), right (N,) bool, off_map (N,) bool)`` of single bursts, served in
    the retrieval order or re-ranked by ``policy``: every query on the whole database, and
    off the map against the database without its own half (unless it lies at the map's edge
    then: one to two radii from the nearest image kept)."""
    feats, right, off = [], [], []
    for sp in splits:
        q_half = _query_halves(sp, db)
        edge = {h: _at_the_edge(sp, db, h) for h in (0, 1)}
        for i in range(len(sp.ranked)):
            for left_out in (None, int(q_half[i])):
                pos = _positions(sp, i, db, left_out)
                if len(pos) < 2 or (left_out is not None and edge[left_out][i]):
                    continue
                ids = sp.ranked[i, pos]
                ll, sq = db.latlon[ids], sp.sq_dist[i, pos]
                lg = sp.logits[i, pos] if rerank else None
                e = sp.edge[i, pos] if rerank and sp.edge is not None else None
                k, w, ew = policy.depth, policy.distance_weight, policy.edge_weight
                est = answer_estimate(ll, sq, lg, served_order(sq, lg, k, w, e, ew), TOP_K)
                right.append(
                    distance_m(est["lat"], est["lon"], *sp.query_latlon[i]) <= MATCH_RADIUS_M
                )
                feats.append(
                    burst_features(ll, sq, lg, depth=k, distance_weight=w, edge=e, edge_weight=ew)
                )
                off.append(left_out is not None)
    return np.array(feats), np.array(right, bool), np.array(off, bool)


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
    ``length`` (the database without half ``left_out``, if given); ``(features (N, 5), right
    (N,))`` of each answer (N <= len(rows): queries with fewer than 2 candidates are skipped)."""
    t_s = _session_times(sp.query_t_s[np.asarray(rows, dtype=np.int64)])
    obs: list[Observation] = []
    feats, right = [], []
    for i, t in zip(rows, t_s, strict=True):
        pos = _positions(sp, i, db, left_out)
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
        recent = recent_belief(hist, params, method)
        past = history_cost([o.cost for o in hist])
        feats.append(sequence_features(ll, prob, len(hist), cost[i, pos], past, recent))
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
    """``(features (N, 6), right (N,), off_map (N,))`` of sequence answers: per traverse one
    session on the whole database in time order, and per half one against the database
    without it, that half's queries (off the map) first, then the others; answers between
    one and two radii from the kept images (the map's edge) are not examples."""
    feats, right, off = [], [], []
    for sp in splits:
        cost = sequence_costs_of(sp, policy, fused)
        q_half = _query_halves(sp, db)
        by_time = [int(i) for i in np.argsort(sp.query_t_s, kind="stable")]
        for left_out in LEFT_OUT:
            rows = by_time
            if left_out is not None:
                rows = [i for i in by_time if q_half[i] == left_out]
                rows += [i for i in by_time if q_half[i] != left_out]
            kept = [i for i in rows if len(_positions(sp, i, db, left_out)) >= 2]
            is_off = np.array(
                [left_out is not None and q_half[i] == left_out for i in kept], dtype=bool
            )
            # the session runs through the map's edge; its answers there are not examples
            use = np.ones(len(kept), bool)
            if left_out is not None:
                use = ~_at_the_edge(sp, db, left_out)[np.asarray(kept, dtype=np.int64)]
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


def off_map_weight(off: np.ndarray, share: float) -> np.ndarray:
    """(N,) weights under which the off-map examples ``off`` carry ``share`` of the total."""
    off = np.asarray(off, dtype=bool)
    n_off, n_on = int(off.sum()), int((~off).sum())
    if not n_off or not n_on:
        return np.ones(len(off))
    return np.where(off, share / (1 - share) * n_on / n_off, 1.0)


def fit_calibration(
    maps: list[tuple[list[RankedSplit], Database]],
    policy: Policy,
    where: str,
    target_precision: float = TARGET_PRECISION,
    sequence_methods: tuple[str, ...] = ("seqslam", "hmm"),
) -> dict[str, Any]:
    """``model.json``'s ``calibration`` block: ``{"retrieval", "rerank", "sequence": {"<method>_
    <costs>": ...}}``, each a :class:`~evpr.confidence.calibrator.Calibrator` dict (the sequence
    ones :class:`~evpr.confidence.product.ProductCalibrator`, when there are off-map examples
    and both right and wrong answers on the map) with its fix
    threshold for ``target_precision`` and what it was fitted on (``where``), from the
    examples of every ``(splits, database)`` of ``maps`` (databases of several sizes); a
    calibrator whose answers were all right or all wrong is left out, and ``skipped`` says so."""
    out: dict[str, Any] = {"target_precision": float(target_precision), "fitted_on": where}
    sequence: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    scored = all(sp.logits is not None for splits, _ in maps for sp in splits)

    def pooled(make) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        parts = [make(splits, db) for splits, db in maps]
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))

    def fit(key: str, target: dict, examples, names, **info) -> None:
        x, y, off = examples
        y, off = np.asarray(y, dtype=bool), np.asarray(off, dtype=bool)
        if not y.any() or y.all():
            skipped[key] = f"{int(y.sum())} right of {len(y)} answers: nothing to calibrate on"
            return
        info.update(fitted_on=where, off_map=int(off.sum()), policy=policy.to_dict())
        info["off_map_share"] = OFF_MAP_SHARE
        weight = off_map_weight(off, OFF_MAP_SHARE)
        if names == SEQUENCE and off.any() and y[~off].any() and not y[~off].all():
            cal = fit_product_with_threshold(
                x, y, off, names, SEQUENCE_ON_MAP, SEQUENCE_PLACE, target_precision, info, weight
            )
        else:
            cal = fit_with_threshold(x, y, names, target_precision, info, weight)
        target[key.rsplit("/", 1)[-1]] = cal.to_dict()

    def bursts(rerank: bool):
        return pooled(lambda splits, db: burst_examples(splits, db, policy, rerank))

    fit("retrieval", out, bursts(False), BURST_RETRIEVAL, order="retrieval")
    if scored:
        fit("rerank", out, bursts(True), BURST_RERANK, order="rerank")
    costs = ("distance", "fused") if scored and policy.distance_weight else ("distance",)
    for method in sequence_methods:
        for c in costs:
            examples = pooled(
                lambda splits, db, m=method, c=c: sequence_examples(
                    splits, db, policy, m, c == "fused"
                )
            )
            fit(f"sequence/{method}_{c}", sequence, examples, SEQUENCE, method=method, costs=c,
                lengths=list(SEQUENCE_LENGTHS))  # fmt: skip
    out["sequence"] = sequence
    if skipped:
        out["skipped"] = skipped
    return out
