"""What one evaluation scores: a database and the query sets of a split, and their recall.

Two databases over the same queries (the ``split`` samples of every traverse):

- ``stretch``: the paper's (Ji et al., Sec. IV-B): the ``split`` samples of ``daytime``, the
  1 km test stretch on the demo route;
- ``route``: the map-scale protocol: every sample of ``daytime`` (all splits: the whole route a
  robot's map holds), so a query must also beat the look-alikes of the train and val stretches.
"""

from __future__ import annotations

import numpy as np

from evpr.core.errors import DatasetError
from evpr.core.geo import latlon_of
from evpr.datasets.format import Dataset
from evpr.learning.evaluation import protocol

#: The databases an evaluation can score against (see the module docstring).
DATABASES = ("stretch", "route")


class Split:
    """Database and query samples of one split.

    Attributes:
        split: the query split (and the database's, for ``database="stretch"``).
        database: ``stretch`` or ``route`` (:data:`DATABASES`).
        db: the database samples, in route order.
        queries: traverse -> its query samples (traverses without any left out).
        latlon: traverse -> float64 (Q, 2) query positions.
        scenario: traverse -> scenario (the paper's table column).
        scenarios: the scenarios in the paper's column order.
    """

    def __init__(self, ds: Dataset, split: str, database: str = "stretch"):
        if protocol.DATABASE_TRAVERSE not in ds.traverses:
            raise DatasetError(
                f"{ds.root}: no '{protocol.DATABASE_TRAVERSE}' traverse for the database"
            )
        if database not in DATABASES:
            raise ValueError(f"database must be one of {DATABASES}, got {database!r}")
        self.split = split
        self.database = database
        db_split = split if database == "stretch" else None
        self.db = ds.samples(protocol.DATABASE_TRAVERSE, db_split)
        self.queries = {t: ds.samples(t, split) for t in ds.traverses}
        self.queries = {t: q for t, q in self.queries.items() if q}
        self.latlon = {t: latlon_of(q) for t, q in self.queries.items()}
        self.scenario = {t: protocol.scenario_of(t) for t in self.queries}
        self.scenarios = protocol.order_scenarios(self.scenario.values())

    def protocol_info(self) -> dict:
        """The ``protocol`` block of the results: what was scored against what."""
        return {
            "database_traverse": protocol.DATABASE_TRAVERSE,
            "database": self.database,
            "database_splits": sorted({s.split for s in self.db}),
            "split": self.split,
            "radius_m": float(protocol.MATCH_RADIUS_M),
            "ns": list(protocol.RECALL_NS),
            "database_size": len(self.db),
            "scenarios": self.scenarios,
            "traverses": self.scenario,
            "unanswerable_queries": "excluded (no database sample within the radius)",
        }


def score(sp: Split, ranked: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per-traverse and per-scenario (pooled) results of one method's rankings
    (traverse -> int (Q, K) database rows, best first)."""
    out: dict[str, dict] = {"traverses": {}, "scenarios": {}}
    db_ll = latlon_of(sp.db)
    for t, r in ranked.items():
        out["traverses"][t] = protocol.score_ranking(r, sp.latlon[t], db_ll).to_dict()
    for sc in sp.scenarios:
        ts = [t for t in ranked if sp.scenario[t] == sc]
        if not ts:
            continue
        width = min(ranked[t].shape[1] for t in ts)
        r = np.concatenate([ranked[t][:, :width] for t in ts])
        ll = np.concatenate([sp.latlon[t] for t in ts])
        out["scenarios"][sc] = protocol.score_ranking(r, ll, db_ll).to_dict()
    return out


def chance(sp: Split) -> dict[str, dict]:
    """Chance Recall@N per traverse and per scenario (pooled), keys as in the JSON."""
    db_ll = latlon_of(sp.db)
    trav = {t: protocol.chance_of(sp.latlon[t], db_ll) for t in sp.queries}
    scen = {}
    for sc in sp.scenarios:
        ll = np.concatenate([sp.latlon[t] for t in sp.queries if sp.scenario[t] == sc])
        scen[sc] = protocol.chance_of(ll, db_ll)
    return {"scenarios": _str_keys(scen), "traverses": _str_keys(trav)}


def _str_keys(d: dict[str, dict[int, float]]) -> dict[str, dict[str, float]]:
    return {c: {str(n): v for n, v in x.items()} for c, x in d.items()}
