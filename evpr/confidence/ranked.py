"""Rankings of one split's queries against a database, and the databases they meet (numpy).

A :class:`RankedSplit` holds one traverse's queries ranked against a :class:`Database`, all
shortlist-shaped; :func:`positions` gives a query's shortlist against the database with or
without a half of the query stretch (the off-map protocol of :mod:`evpr.confidence.fitting`),
:func:`query_halves` which half each query lies in, and :func:`at_the_edge` the queries
neither on the map nor clearly off it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evpr.confidence.features import FAR_RADII, SHORTLIST
from evpr.core.geo import MATCH_RADIUS_M, distance_m, latlon_of
from evpr.core.scoring import RerankPolicy

#: How deep rankings are made: the database without a half still fills a shortlist.
RANKED_DEPTH = 3 * SHORTLIST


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

    @classmethod
    def of_shortlists(
        cls,
        samples: list,
        ranked: np.ndarray,
        sq_dist: np.ndarray,
        logits: np.ndarray | None,
        edge: np.ndarray | None = None,
    ) -> RankedSplit:
        """The split of ``samples`` (anything with ``lat``, ``lon`` in degrees and ``t_us``,
        e.g. :class:`evpr.datasets.format.Sample`) and their scored shortlists, as float64."""

        def f64(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else np.asarray(a, dtype=np.float64)

        return cls(
            query_latlon=latlon_of(samples),
            query_t_s=np.array([s.t_us / 1e6 for s in samples], dtype=np.float64),
            ranked=np.asarray(ranked),
            sq_dist=f64(sq_dist),
            logits=f64(logits),
            edge=f64(edge),
        )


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


#: The served re-ranking the calibrators are fitted for (one type: :class:`evpr.core.scoring.RerankPolicy`).
Policy = RerankPolicy


def query_halves(sp: RankedSplit, db: Database) -> np.ndarray:
    """int (Q,) the half of the query stretch each query lies in (its nearest stretch image's)."""
    inside = np.flatnonzero(db.group >= 0)
    ql, dl = sp.query_latlon, db.latlon[inside]
    d = distance_m(ql[:, None, 0], ql[:, None, 1], dl[None, :, 0], dl[None, :, 1])
    return db.group[inside][np.argmin(d, axis=1)]


def positions(sp: RankedSplit, i: int, db: Database, left_out: int | None) -> np.ndarray:
    """The first :data:`SHORTLIST` positions of query ``i``'s ranking whose images the
    database keeps (all, or all but the half ``left_out``): its shortlist against that
    database, as the service would retrieve it (rankings are :data:`RANKED_DEPTH` deep so
    that one without a half still holds a full shortlist)."""
    if left_out is None:
        return np.arange(min(SHORTLIST, sp.ranked.shape[1]))
    return np.flatnonzero(db.group[sp.ranked[i]] != left_out)[:SHORTLIST]


#: The databases each query meets: the whole one, then without either half.
LEFT_OUT = (None, 0, 1)


def at_the_edge(sp: RankedSplit, db: Database, left_out: int) -> np.ndarray:
    """bool (Q,): queries between one and two radii from the nearest image the database keeps
    without the half ``left_out``: neither on the map nor clearly off it (an answer at the
    map's edge 40 m away is a near miss, not a look-alike), left out of the examples."""
    kept = db.latlon[db.group != left_out]
    ql = sp.query_latlon
    d = distance_m(ql[:, None, 0], ql[:, None, 1], kept[None, :, 0], kept[None, :, 1]).min(1)
    return (d > MATCH_RADIUS_M) & (d <= FAR_RADII * MATCH_RADIUS_M)
