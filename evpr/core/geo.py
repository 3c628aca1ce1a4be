"""Geodesy on GPS fixes: haversine distances and distances along a route.

All positions are WGS84 latitude / longitude in degrees; all distances are metres. The paper
(Ji et al., Sec. IV-C) counts a retrieval as correct when the retrieved database image lies
within 35 m of the query (:data:`MATCH_RADIUS_M`).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

#: Mean Earth radius (IUGG), metres.
EARTH_RADIUS_M = 6_371_008.8

#: A retrieval is correct within this distance of the query (Ji et al., Sec. IV-C, "Metrics").
MATCH_RADIUS_M = 35.0


def latlon_of(items: Iterable) -> np.ndarray:
    """float64 (N, 2) latitude / longitude in degrees of ``items``: anything with ``lat`` and
    ``lon`` (dataset samples, database entries, matches); (0, 2) for none."""
    return np.array([(s.lat, s.lon) for s in items], dtype=np.float64).reshape(-1, 2)


def distance_m(lat1, lon1, lat2, lon2):
    """Great-circle (haversine) distance in metres.

    Arguments are degrees and broadcast like numpy arrays; scalars give a Python float.
    """
    la1, lo1, la2, lo2 = (
        np.radians(np.asarray(v, dtype=np.float64)) for v in (lat1, lon1, lat2, lon2)
    )
    h = np.sin((la2 - la1) / 2) ** 2 + np.cos(la1) * np.cos(la2) * np.sin((lo2 - lo1) / 2) ** 2
    d = 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))
    return float(d) if np.ndim(d) == 0 else d


def pairwise_m(a_latlon: np.ndarray, b_latlon: np.ndarray) -> np.ndarray:
    """All distances between two sets of positions.

    Args:
        a_latlon: (N, 2) latitude, longitude in degrees.
        b_latlon: (M, 2) latitude, longitude in degrees.

    Returns:
        float64 (N, M) distances in metres.
    """
    a = np.asarray(a_latlon, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b_latlon, dtype=np.float64).reshape(-1, 2)
    return np.asarray(distance_m(a[:, None, 0], a[:, None, 1], b[None, :, 0], b[None, :, 1]))


def cumulative_m(latlon: np.ndarray) -> np.ndarray:
    """Distance travelled along a polyline of fixes.

    Args:
        latlon: (N, 2) positions in degrees, in travel order.

    Returns:
        float64 (N,) metres from the first fix (0 at index 0, non-decreasing).
    """
    p = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return np.zeros(0)
    steps = np.asarray(distance_m(p[:-1, 0], p[:-1, 1], p[1:, 0], p[1:, 1])).reshape(-1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def route_length_m(latlon: np.ndarray) -> float:
    """Length in metres of the polyline through ``latlon`` (N, 2)."""
    c = cumulative_m(latlon)
    return float(c[-1]) if len(c) else 0.0


def interpolate_track(t_query: np.ndarray, t_fix: np.ndarray, latlon_fix: np.ndarray) -> np.ndarray:
    """Positions at ``t_query`` by linear interpolation between fixes (clamped at the ends).

    Args:
        t_query: (Q,) times (any unit, same as ``t_fix``).
        t_fix: (N,) increasing fix times.
        latlon_fix: (N, 2) fix positions in degrees.

    Returns:
        float64 (Q, 2) positions in degrees.
    """
    tq = np.asarray(t_query, dtype=np.float64)
    tf = np.asarray(t_fix, dtype=np.float64)
    ll = np.asarray(latlon_fix, dtype=np.float64).reshape(-1, 2)
    return np.stack([np.interp(tq, tf, ll[:, 0]), np.interp(tq, tf, ll[:, 1])], axis=-1)
