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
the sequence estimate is labelled the same way (:mod:`evpr.confidence.sessions`; the
rankings and databases: :mod:`evpr.confidence.ranked`). Nothing here looks at the test split.

The fix threshold of a calibrator is the lowest that reaches the target precision; a sequence
calibrator's is also raised until at most :data:`~evpr.confidence.calibrator.OFF_MAP_BUDGET`
(1 %) of its off-map examples would get a fix, against each database of ``maps`` (pooled, a
budget held on val failed on a world of another generator: 13 of 488 off-map test fixes).
Single bursts get no such bound: their off-map examples are too few to estimate a 1 % tail
from, and on the demo route the bound cut the test fixes from 194 to 14 of 600 to spare 1 of
554 off-map fixes, already under 1 % (docs/confidence.md, "The off-map budget").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from evpr.confidence.calibrator import OFF_MAP_BUDGET, TARGET_PRECISION, fit_with_threshold
from evpr.confidence.features import (
    BURST_RERANK,
    BURST_RETRIEVAL,
    SEQUENCE,
    answer_estimate,
    burst_features,
    served_order,
)
from evpr.confidence.product import fit_product_with_threshold
from evpr.confidence.ranked import (
    Database,
    Policy,
    RankedSplit,
    at_the_edge,
    positions,
    query_halves,
)
from evpr.confidence.sessions import SEQUENCE_LENGTHS, sequence_examples
from evpr.core.geo import MATCH_RADIUS_M, distance_m

#: Matches pooled into a single burst's estimate (the service's default ``top_k``).
TOP_K = 10
#: The share of the weight (of the fit and of the threshold's precision) the off-map examples
#: carry: the prior that an answer comes from off the map. Half the examples are off the map;
#: at their full weight a single burst's p_correct is under-confident on the map (demo route:
#: ECE 0.19 at 1/2, 0.08 at 1/5; docs/confidence.md).
OFF_MAP_SHARE = 0.2
#: The sequence calibrators have two factors (:mod:`evpr.confidence.product`), whether the
#: robot is on the map at all and whether the estimate is the right place of it, each read
#: every feature: splitting them (history cost and burst gap for the first, the belief for the
#: second) gave 2-6x the off-map false fixes on the whole route (docs/confidence.md).
SEQUENCE_ON_MAP = SEQUENCE
SEQUENCE_PLACE = SEQUENCE


def burst_examples(
    splits: list[RankedSplit], db: Database, policy: Policy, rerank: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(features (N, F), right (N,) bool, off_map (N,) bool)`` of single bursts, served in
    the retrieval order or re-ranked by ``policy``: every query on the whole database, and
    off the map against the database without its own half (unless it lies at the map's edge
    then: one to two radii from the nearest image kept)."""
    feats, right, off = [], [], []
    for sp in splits:
        q_half = query_halves(sp, db)
        edge = {h: at_the_edge(sp, db, h) for h in (0, 1)}
        for i in range(len(sp.ranked)):
            for left_out in (None, int(q_half[i])):
                pos = positions(sp, i, db, left_out)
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
    off_map_budget: float | None = OFF_MAP_BUDGET,
) -> dict[str, Any]:
    """``model.json``'s ``calibration`` block: ``{"retrieval", "rerank", "sequence": {"<method>_
    <costs>": ...}}``, each a :class:`~evpr.confidence.calibrator.Calibrator` dict (a
    sequence one a :class:`~evpr.confidence.product.ProductCalibrator` when there are off-map
    examples and both right and wrong answers on the map) with its fix threshold for
    ``target_precision`` (the sequence ones also for ``off_map_budget``: the most of the
    off-map examples they may fix against each database; None: no bound), and what it was
    fitted on (``where``), from the
    examples of every ``(splits, database)`` of ``maps`` (databases of several sizes); a
    calibrator whose answers were all right or all wrong is left out, and ``skipped`` says so."""
    out: dict[str, Any] = {"target_precision": float(target_precision), "fitted_on": where}
    if off_map_budget is not None:
        out["off_map_budget"] = float(off_map_budget)
    sequence: dict[str, Any] = {}
    skipped: dict[str, str] = {}
    scored = all(sp.logits is not None for splits, _ in maps for sp in splits)

    def pooled(make) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every map's examples, and the map each one was ranked against."""
        parts = [make(splits, db) for splits, db in maps]
        group = np.concatenate([np.full(len(p[1]), k) for k, p in enumerate(parts)])
        return (*(np.concatenate([p[i] for p in parts]) for i in range(3)), group)

    def fit(key: str, target: dict, examples, names, **info) -> None:
        x, y, off, group = examples
        y, off = np.asarray(y, dtype=bool), np.asarray(off, dtype=bool)
        if not y.any() or y.all():
            skipped[key] = f"{int(y.sum())} right of {len(y)} answers: nothing to calibrate on"
            return
        info.update(fitted_on=where, off_map=int(off.sum()), policy=policy.to_dict())
        info["off_map_share"] = OFF_MAP_SHARE
        weight = off_map_weight(off, OFF_MAP_SHARE)
        # the budget is the sequence calibrators', whichever form they take (module doc)
        budget = off_map_budget if names == SEQUENCE else None
        if names == SEQUENCE and off.any() and y[~off].any() and not y[~off].all():
            cal = fit_product_with_threshold(
                x, y, off, names, SEQUENCE_ON_MAP, SEQUENCE_PLACE, target_precision, info,
                weight, budget, group,
            )  # fmt: skip
        else:  # single bursts, or sequences without both labels on the map: one logistic
            cal = fit_with_threshold(
                x, y, names, target_precision, info, weight, off, budget, group
            )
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
