"""One query's shortlist, as sequence matching sees it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evpr.errors import EvprError


@dataclass(frozen=True)
class Observation:
    """The shortlist of one query.

    Attributes:
        t_s: query time, seconds (the window's end, in the sensor clock).
        ids: int64 (K,) database rows of the candidates (K >= 1).
        latlon: float64 (K, 2) their positions, degrees.
        cost: float64 (K,) lower is better: squared descriptor distances (what FAISS returns),
            or ``-logit`` of the re-ranker.
        positions: optional (K,) route positions of the candidates (SeqSLAM), float64; NaN
            where a candidate has none.
        routes: optional (K,) route (sequence) ids of the candidates, int64; -1 where none.
    """

    t_s: float
    ids: np.ndarray
    latlon: np.ndarray
    cost: np.ndarray
    positions: np.ndarray | None = None
    routes: np.ndarray | None = None

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        k = len(ids)
        if k == 0:
            raise EvprError("an observation needs at least one candidate")
        latlon = np.asarray(self.latlon, dtype=np.float64).reshape(-1, 2)
        cost = np.asarray(self.cost, dtype=np.float64).reshape(-1)
        if latlon.shape[0] != k or cost.shape[0] != k:
            raise EvprError(
                f"observation: {k} ids but {latlon.shape[0]} positions and {cost.shape[0]} costs"
            )
        if not np.isfinite(cost).all() or not np.isfinite(latlon).all():
            raise EvprError("observation: costs and positions must be finite")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "latlon", latlon)
        object.__setattr__(self, "cost", cost)
        object.__setattr__(self, "t_s", float(self.t_s))
        for name, dtype in (("positions", np.float64), ("routes", np.int64)):
            v = getattr(self, name)
            if v is not None:
                v = np.asarray(v, dtype=dtype).reshape(-1)
                if len(v) != k:
                    raise EvprError(f"observation: {k} ids but {len(v)} {name}")
                object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def nbytes(self) -> int:
        """Memory of the arrays, bytes."""
        extra = sum(v.nbytes for v in (self.positions, self.routes) if v is not None)
        return self.ids.nbytes + self.latlon.nbytes + self.cost.nbytes + extra
