"""The paper's evaluation protocol (Ji et al., Sec. IV-B/C), in numpy.

- Database: the ``test`` split of the ``daytime`` traverse ("The database for retrieval is
  built using the test set from the daytime").
- Queries: the ``test`` split of every traverse ("we use test samples from all 6 scenarios as
  queries").
- A retrieved database sample is correct when it lies within 35 m of the query
  (:data:`evpr.core.geo.MATCH_RADIUS_M`; the paper says "less than 35m", we count
  ``d <= 35 m``: only exact ties differ).
- Recall@N for N = 1, 5, 10, 15, 20, 30: the fraction of queries with at least one correct
  sample among their first N results (computed by :func:`evpr.core.recall.recall_at_n`,
  shared with training's validation).
- Chance level: the mean fraction of the database within 35 m of a query, i.e. the Recall@1
  of a blind guess; :func:`chance_recall` extends it to Recall@N (N guesses without
  replacement), so every table row has its blind-guess reference.

Queries with no database sample within the radius cannot be answered; they are counted
(``n_unanswerable``) and excluded from the recall, as in NetVLAD's protocol.

Scenarios: Brisbane-Event-VPR has two sunset traverses (``sunset1``, ``sunset2``) but the
paper's tables have one "sunset" column. :func:`scenario_of` maps a traverse to its scenario
by stripping trailing digits, and a scenario's recall is computed over the union of its
traverses' queries (a query-weighted average); per-traverse figures are kept as well.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from evpr.core.geo import MATCH_RADIUS_M, pairwise_m

#: The N of Recall@N in the paper's tables.
RECALL_NS: tuple[int, ...] = (1, 5, 10, 15, 20, 30)

#: The traverse whose test split is the database.
DATABASE_TRAVERSE = "daytime"

#: The paper's column order (Table II/III); other scenarios follow, sorted.
SCENARIO_ORDER: tuple[str, ...] = ("daytime", "sunset", "sunrise", "morning", "night")

__all__ = [
    "DATABASE_TRAVERSE",
    "MATCH_RADIUS_M",
    "RECALL_NS",
    "SCENARIO_ORDER",
    "QuerySetResult",
    "chance_level",
    "chance_of",
    "chance_recall",
    "ground_truth",
    "order_scenarios",
    "scenario_of",
    "score_ranking",
]


def scenario_of(traverse: str) -> str:
    """The scenario (table column) of a traverse: ``sunset1`` -> ``sunset``, ``night`` -> ``night``."""
    s = re.sub(r"[_-]?\d+$", "", traverse)
    return s or traverse


def order_scenarios(scenarios: Iterable[str]) -> list[str]:
    """Scenarios in the paper's column order, unknown ones after it (sorted), no duplicates."""
    uniq = list(dict.fromkeys(scenarios))
    known = [s for s in SCENARIO_ORDER if s in uniq]
    return known + sorted(s for s in uniq if s not in SCENARIO_ORDER)


def ground_truth(
    query_latlon: np.ndarray, db_latlon: np.ndarray, radius_m: float = MATCH_RADIUS_M
) -> np.ndarray:
    """Which database samples are correct answers for each query.

    Args:
        query_latlon: (Q, 2) degrees.
        db_latlon: (M, 2) degrees.
        radius_m: match radius in metres (paper: 35 m).

    Returns:
        bool (Q, M): ``True`` where the database sample lies within ``radius_m`` of the query.
    """
    return pairwise_m(query_latlon, db_latlon) <= float(radius_m)


def chance_level(positives: np.ndarray) -> float:
    """Mean fraction of the database within the radius of a query (a blind guess's Recall@1)."""
    positives = np.asarray(positives, dtype=bool)
    if positives.shape[0] == 0 or positives.shape[1] == 0:
        return float("nan")
    return float(positives.mean(axis=1).mean())


def chance_recall(positives: np.ndarray, ns: Sequence[int] = RECALL_NS) -> dict[int, float]:
    """Expected Recall@N of N distinct database samples drawn uniformly at random.

    For a query with p positives among M samples: ``1 - C(M-p, N) / C(M, N)``
    (= p / M at N = 1, :func:`chance_level`).
    """
    positives = np.asarray(positives, dtype=bool)
    q, m = positives.shape
    if q == 0 or m == 0:
        return {int(n): float("nan") for n in ns}
    p = positives.sum(axis=1).astype(np.float64)
    out = {}
    for n in ns:
        n_eff = min(int(n), m)
        # prod_{i<N} (M-p-i)/(M-i): the probability that none of the N draws is a positive
        i = np.arange(n_eff, dtype=np.float64)
        miss = np.prod(np.clip((m - p[:, None] - i) / (m - i), 0.0, 1.0), axis=1)
        out[int(n)] = float(np.mean(1.0 - miss))
    return out


@dataclass
class QuerySetResult:
    """Recall of one method on one query set (a traverse or a scenario).

    Attributes:
        recall: ``{N: Recall@N}`` over the answerable queries.
        chance: ``{N: chance Recall@N}`` over the same queries.
        n_queries: answerable queries (at least one database sample within the radius).
        n_unanswerable: queries excluded because no database sample is within the radius.
        errors: answerable queries whose first answer is wrong (1 - Recall@1, counted).
        error_m: the median distance in metres from those queries to their wrong first
            answer (NaN without errors): 35-70 m is a near miss, hundreds of metres a
            look-alike elsewhere on the route (docs/training.md, "Where the retriever's errors
            are").
    """

    recall: dict[int, float]
    chance: dict[int, float]
    n_queries: int
    n_unanswerable: int
    errors: int = 0
    error_m: float = float("nan")

    def to_dict(self) -> dict:
        return {
            "recall": {str(k): v for k, v in self.recall.items()},
            "chance": {str(k): v for k, v in self.chance.items()},
            "n_queries": self.n_queries,
            "n_unanswerable": self.n_unanswerable,
            "errors": self.errors,
            "error_m": self.error_m,
        }


def score_ranking(
    ranked: np.ndarray,
    query_latlon: np.ndarray,
    db_latlon: np.ndarray,
    ns: Sequence[int] = RECALL_NS,
    radius_m: float = MATCH_RADIUS_M,
) -> QuerySetResult:
    """Recall@N and chance of ranked results, excluding the queries that have no positive.

    Recall@N is :func:`evpr.core.recall.recall_at_n` (one implementation for training's
    validation and these tables).

    Args:
        ranked: int (Q, K) database indices, best first (K >= 1).
        query_latlon: (Q, 2) degrees; db_latlon: (M, 2) degrees.
    """
    from evpr.core.recall import recall_at_n

    r = recall_at_n(ranked, query_latlon, db_latlon, ns, radius_m)
    dist = pairwise_m(query_latlon, db_latlon)  # (Q, M) metres
    pos = dist <= float(radius_m)
    ok = pos.any(axis=1)
    top = np.asarray(ranked, dtype=np.int64)[:, 0]  # -1: padding, no answer
    has = (top >= 0) & (dist.shape[1] > 0)
    first = np.full(len(top), np.nan)  # metres from each query to its first answer
    first[has] = dist[np.flatnonzero(has), top[has]]
    wrong = ok & ~(first <= float(radius_m))
    far = first[wrong & np.isfinite(first)]
    return QuerySetResult(
        recall={int(k): float(v) for k, v in r["recall"].items()},
        chance=chance_recall(pos[ok], ns),
        n_queries=int(r["n_queries"]),
        n_unanswerable=int(r["n_unanswerable"]),
        errors=int(wrong.sum()),
        error_m=float(np.median(far)) if far.size else float("nan"),
    )


def chance_of(
    query_latlon: np.ndarray,
    db_latlon: np.ndarray,
    ns: Sequence[int] = RECALL_NS,
    radius_m: float = MATCH_RADIUS_M,
) -> dict[int, float]:
    """Chance Recall@N (:func:`chance_recall`) over the answerable queries."""
    pos = ground_truth(query_latlon, db_latlon, radius_m)
    return chance_recall(pos[pos.any(axis=1)], ns)
