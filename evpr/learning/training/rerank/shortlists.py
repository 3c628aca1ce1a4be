"""Shortlists: what the re-ranker meets when serving, mined on the train split.

For each train query the top-K database images by the frozen retrieval descriptor (K spans the
serving depths, 5-30), labelled by GPS: a candidate within ``radius_m`` (the paper's 35 m,
Sec. IV-B) is the same place (1), any other a different place (0). Labels come from the
positions alone, so no candidate within the radius is ever labelled negative. A query whose
shortlist holds no positive while the database has one gets its GPS-nearest database image in
place of the last candidate, so that every query with a place in the database teaches the
classifier what a match looks like (as R2Former and the Reranking Transformers train on the
global model's shortlists).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evpr.core.geo import MATCH_RADIUS_M, pairwise_m
from evpr.core.recall import rank_by_distance
from evpr.core.scoring import candidate_sq_distances


@dataclass
class Shortlists:
    """Per query: K candidates (database rows), their labels and squared descriptor distances.

    Attributes:
        cand: int64 (Q, K) database rows, retrieval order (a forced positive last).
        label: bool (Q, K) True where the candidate lies within the radius of the query.
        weight: bool (Q, K) False for candidates between ``pos_radius_m`` and the radius:
            the same place by the metric, but too far to teach what a match looks like
            (neither positive nor negative in the loss; NetVLAD's 10 m / 25 m gap).
        sq_dist: float32 (Q, K) squared L2 distance of the retrieval descriptors.
        forced: bool (Q,) the last candidate was replaced by the GPS-nearest positive.
        dist_m: float64 (Q, M) query-to-database distances in metres (random negatives).
    """

    cand: np.ndarray
    label: np.ndarray
    weight: np.ndarray
    sq_dist: np.ndarray
    forced: np.ndarray
    dist_m: np.ndarray

    def __len__(self) -> int:
        return int(self.cand.shape[0])


def mine_shortlists(
    q_desc: np.ndarray,
    db_desc: np.ndarray,
    q_latlon: np.ndarray,
    db_latlon: np.ndarray,
    k: int,
    radius_m: float = MATCH_RADIUS_M,
    exclude: np.ndarray | None = None,
    pos_radius_m: float | None = None,
) -> Shortlists:
    """The shortlists of ``q_desc`` (Q, D) in ``db_desc`` (M, D).

    Args:
        k: shortlist length (clipped to M, or M - 1 with ``exclude``).
        radius_m: same place within this distance.
        pos_radius_m: positives the loss learns from lie within this distance (default:
            ``radius_m``); candidates between the two get weight 0.
        exclude: int64 (Q,) a database row each query must not meet (its own input when the
            query and database are one modality), or -1 for none.
    """
    q = np.asarray(q_desc, np.float32)
    d = np.asarray(db_desc, np.float32)
    dist_m = pairwise_m(q_latlon, db_latlon)
    if exclude is not None:
        ex = np.asarray(exclude, np.int64)
        rows = np.flatnonzero(ex >= 0)
        dist_m[rows, ex[rows]] = np.inf  # never a positive, never a candidate
    k = min(int(k), d.shape[0] - (1 if exclude is not None else 0))
    ranked = rank_by_distance(q, d, k + (1 if exclude is not None else 0))
    if exclude is not None:  # drop the excluded row where it appears, keep k
        keep = ranked != np.asarray(exclude, np.int64)[:, None]
        ranked = np.stack([r[m][:k] for r, m in zip(ranked, keep, strict=True)])
    pr = radius_m if pos_radius_m is None else min(float(pos_radius_m), radius_m)
    has_pos = (dist_m <= pr).any(axis=1)
    forced = has_pos & ~(np.take_along_axis(dist_m, ranked, axis=1) <= pr).any(axis=1)
    if forced.any():
        ranked[forced, -1] = dist_m[forced].argmin(axis=1)
    dm = np.take_along_axis(dist_m, ranked, axis=1)
    label = dm <= radius_m
    weight = (dm <= pr) | ~label
    sq = candidate_sq_distances(q, d, ranked)
    return Shortlists(ranked.astype(np.int64), label, weight, sq, forced, dist_m)


def near_far_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` separating ``labels`` True from False (the
    Mann-Whitney statistic, ties counted half); NaN without both classes."""
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(labels, bool).ravel()
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="stable")
    ranks = np.empty(len(s), np.float64)
    ranks[order] = np.arange(1, len(s) + 1)
    # average the ranks of ties
    _, inv, counts = np.unique(s, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    ranks = (sums / counts)[inv]
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))
