"""One query's shortlist, as sequence matching sees it."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from evpr.core.errors import EvprError
from evpr.core.geo import EARTH_RADIUS_M

_SHIFT = np.int64(1) << np.int64(40)


def route_keys(routes: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """One int64 per (route, rounded position): ``route * 2**40 + round(position)``."""
    return routes.astype(np.int64) * _SHIFT + np.round(positions).astype(np.int64)


@dataclass(frozen=True)
class Observation:
    """The shortlist of one query.

    Attributes:
        t_s: query time, seconds (the window's end, in the sensor clock).
        ids: int64 (K,) database rows of the candidates (K >= 1).
        latlon: float64 (K, 2) their positions, degrees.
        cost: float64 (K,) lower is better: squared descriptor distances (what FAISS returns),
            or the fused costs ``distance - logit / w`` of a re-ranked request (distance units,
            possibly negative; only differences within a query matter).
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
    #: Matching's per-entry caches (emissions, the transition from the previous entry), so a
    #: session's next request computes only what its new query adds.
    cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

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

    @cached_property
    def fingerprint(self) -> tuple[float, bytes]:
        """``(t_s, BLAKE2b digest of the candidates' positions)``: what a transition to or from
        this query depends on. Caches key on it rather than on the object, so that they stay
        valid for a copy (a session read back from the shared store of several processes); the
        digest, unlike ``hash()``, is the same in every process."""
        return self.t_s, hashlib.blake2b(self.latlon.tobytes(), digest_size=16).digest()

    @cached_property
    def unit_xyz(self) -> np.ndarray:
        """float64 (K, 3) the candidates on the unit sphere (for fast great-circle distances)."""
        lat, lon = np.radians(self.latlon[:, 0]), np.radians(self.latlon[:, 1])
        c = np.cos(lat)
        return np.stack([c * np.cos(lon), c * np.sin(lon), np.sin(lat)], axis=1)

    def distances_m(self, other: Observation) -> np.ndarray:
        """float64 (K, K_other) great-circle distances to ``other``'s candidates, metres."""
        dot = np.clip(self.unit_xyz @ other.unit_xyz.T, -1.0, 1.0)
        chord = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * dot))
        return 2.0 * EARTH_RADIUS_M * np.arcsin(np.minimum(chord / 2.0, 1.0))

    @cached_property
    def route_table(self) -> tuple[np.ndarray, np.ndarray] | None:
        """SeqSLAM's lookup: sorted route keys (:func:`route_keys`) of the candidates with a
        position, and their costs relative to the best candidate; None without positions."""
        if self.positions is None:
            return None
        ok = np.isfinite(self.positions)
        r = self.routes if self.routes is not None else np.zeros(len(self), dtype=np.int64)
        keys = route_keys(r[ok], self.positions[ok])
        rel = (self.cost - self.cost.min())[ok]
        order = np.argsort(keys, kind="stable")
        return keys[order], rel[order]

    @property
    def nbytes(self) -> int:
        """Memory of the arrays, bytes."""
        extra = sum(v.nbytes for v in (self.positions, self.routes) if v is not None)
        return self.ids.nbytes + self.latlon.nbytes + self.cost.nbytes + extra
