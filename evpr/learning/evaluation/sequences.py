"""Sequence matching and temporal-window ensembles in ``evpr evaluate`` (``docs/sequences.md``).

- ``--sequence L``: each traverse's queries in time order; query ``n`` is ranked by sequence
  matching (:mod:`evpr.sequence`) over queries ``n-L+1 .. n`` of its traverse (fewer at the
  traverse's start), over each query's top :data:`SEQUENCE_DEPTH` retrieval candidates. The
  database's route order is its traverse's frame order. Ranks beyond the shortlist are not
  given (Recall@N for N <= the depth).
- ``--windows W1,W2,...``: each query embedded with every window length (ms) ending at its
  time; a database image's distance is the mean of its squared distances to the windows'
  descriptors, i.e. the squared distance to their mean plus their spread, so one exact search
  with the mean descriptor ranks by it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from evpr.core.geo import latlon_of
from evpr.core.scoring import candidate_sq_distances, fused_costs
from evpr.datasets.format import Sample
from evpr.sequence import Observation, SequenceParams, rank_last

#: Retrieval candidates per query that sequence matching sees (the service's default depth).
SEQUENCE_DEPTH = 30
#: Sequence lengths of the evaluation's default ``--sequence``.
DEFAULT_LENGTHS = (1, 2, 5, 10)


#: ``--sequence-costs``: what a query's candidates cost in sequence matching.
COSTS = ("auto", "distance", "fused")


def method_key(length: int, windows: Sequence[float] | None = None, costs: str = "distance") -> str:
    """``sequence_5``, ``sequence_5_w10-25-50`` or ``sequence_5_fused``: the method key."""
    w = "_w" + "-".join(f"{v:g}" for v in windows) if windows else ""
    return f"sequence_{int(length)}{w}" + ("_fused" if costs == "fused" else "")


def method_label(
    length: int, method: str, windows: Sequence[float] | None = None, costs: str = "distance"
) -> str:
    w = f", windows {'/'.join(f'{v:g}' for v in windows)} ms" if windows else ""
    by = "fused" if costs == "fused" else "retrieval"
    return f"Ours ({by}, sequence {int(length)}, {method}{w})"


def sequence_costs(
    sq_dist: np.ndarray, logits: np.ndarray | None = None, distance_weight: float = 0.0
) -> np.ndarray:
    """float64 (Q, S) costs of the shortlists: the squared descriptor distances, or with
    ``logits`` (Q, S) the fused costs ``distance - logit / distance_weight`` (the service's
    ``EVPR_SEQUENCE_RERANK``; the fused score ``logit - w * distance`` divided by ``-w``)."""
    if logits is None:
        return np.asarray(sq_dist, dtype=np.float64)
    return fused_costs(logits, sq_dist, distance_weight)  # raises without a weight > 0


def fused_queries(retr_by_window: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The windows' mean descriptor and spread: float32 (Q, D) and float64 (Q,).

    For any database descriptor ``d``: ``mean_w |q_w - d|^2 = |mean - d|^2 + spread``.
    """
    stack = np.stack([np.asarray(r, dtype=np.float64) for r in retr_by_window])  # (W, Q, D)
    mean = stack.mean(axis=0)
    spread = ((stack - mean) ** 2).sum(axis=2).mean(axis=0)
    return mean.astype(np.float32), spread


def sequence_rankings(
    queries: Mapping[str, list[Sample]],
    query_retr: Mapping[str, np.ndarray],
    retrieved: Mapping[str, np.ndarray],
    db: list[Sample],
    db_retr: np.ndarray,
    length: int,
    method: str,
    params: SequenceParams = SequenceParams(),
    spread: Mapping[str, np.ndarray] | None = None,
    logits: Mapping[str, np.ndarray] | None = None,
    distance_weight: float = 0.0,
    edge_cost: Mapping[str, np.ndarray] | None = None,
    edge_weight: float = 0.0,
) -> dict[str, np.ndarray]:
    """Per traverse: int64 (Q, S) database indices ranked by sequence matching, in the order of
    ``queries[t]`` (S = the shortlist, ``retrieved[t]``'s width).

    Args:
        queries: the query samples of each traverse (any order: matched in time order).
        query_retr: their descriptors (Q, D) (the windows' mean for an ensemble).
        retrieved: their retrieval shortlists, int (Q, S) database indices, nearest first.
        db: the database samples; db_retr: their descriptors (M, D).
        spread: optional per-traverse (Q,) spread of a window ensemble, added to the costs.
        logits: optional per-traverse (Q, S) re-ranker logits of the shortlists: the costs are
            then fused with ``distance_weight`` (:func:`sequence_costs`).
        edge_cost, edge_weight: optional per-traverse (Q, S) edge-check costs of the
            shortlists (:mod:`evpr.events.edges`) and their weight: with ``logits``, added to
            the distances before the fusion, as the service's sessions do.
    """
    routes: dict[str, int] = {}
    db_route = np.array([routes.setdefault(s.traverse, len(routes)) for s in db], np.int64)
    db_pos = np.array([s.index for s in db], np.float64)
    db_ll = latlon_of(db)
    out: dict[str, np.ndarray] = {}
    for t, samples in queries.items():
        short = np.asarray(retrieved[t], dtype=np.int64)
        cost = candidate_sq_distances(query_retr[t], db_retr, short).astype(np.float64)
        if spread is not None:
            cost = cost + spread[t][:, None]
        if logits is not None:
            edge = None if edge_cost is None else edge_cost[t]
            cost = fused_costs(logits[t], cost, distance_weight, edge, edge_weight)
        order = np.argsort([s.t_us for s in samples], kind="stable")
        obs: list[Observation] = []
        ranked = np.empty_like(short)
        for i in order:
            ids = short[i]
            obs.append(
                Observation(
                    t_s=samples[i].t_us / 1e6,
                    ids=ids,
                    latlon=db_ll[ids],
                    cost=cost[i],
                    positions=db_pos[ids],
                    routes=db_route[ids],
                )
            )
            rank, _ = rank_last(obs[-length:], params, method)
            ranked[i] = ids[rank]
        out[t] = ranked
    return out
