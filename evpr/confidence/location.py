"""The location estimate of a ranked answer: its matches pooled near the first (numpy only).

Shared by the service (the answer's ``location``), sequence sessions, and the calibration that
labels an estimate right when it lies within the paper's 35 m of the truth (Ji et al., Sec.
IV-C).
"""

from __future__ import annotations

import numpy as np

from evpr.core.geo import MATCH_RADIUS_M, distance_m

#: Squared-descriptor-distance scale of the retrieval order's match weights
#: ``exp(-(d_i - d_1) / scale)`` (unit descriptors: 0..4).
DISTANCE_SCALE = 0.05


def match_weights(
    sq_dist: np.ndarray, probabilities: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """``(weights (K,), evidence)`` of ranked matches (best first) for :func:`estimate_location`:
    the re-rank probabilities and the first one's, or without them softmax-like weights over
    the squared descriptor distances and ``max(0, 1 - d_1 / 2)`` (the first one's cosine)."""
    if probabilities is not None:
        p = np.asarray(probabilities, dtype=np.float64)
        return p, float(p[0])
    d = np.asarray(sq_dist, dtype=np.float64)
    return np.exp(-(d - d[0]) / DISTANCE_SCALE), max(0.0, 1.0 - float(d[0]) / 2.0)


def estimate_location(
    lat: np.ndarray, lon: np.ndarray, weights: np.ndarray, evidence: float = 1.0
) -> dict:
    """Weighted centroid of the matches within :data:`MATCH_RADIUS_M` of the best-ranked one.

    Args:
        lat, lon: (K,) positions of the ranked matches (best first), degrees; K >= 1.
        weights: (K,) non-negative evidence per match (:func:`match_weights`).
        evidence: how much the best match itself is believed, in [0, 1].

    Returns:
        ``{"lat", "lon", "confidence", "support"}``: confidence = (weight share of the matches
        within 35 m of the best one) x ``evidence``; support = how many matches those are
        (the best one included).
    """
    lat, lon = np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)
    w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    near = np.asarray(distance_m(lat[0], lon[0], lat, lon)) <= MATCH_RADIUS_M
    wn = w[near]
    if wn.sum() > 0:
        c_lat = float(np.average(lat[near], weights=wn))
        c_lon = float(np.average(lon[near], weights=wn))
    else:
        c_lat, c_lon = float(lat[0]), float(lon[0])
    share = float(wn.sum() / w.sum()) if w.sum() > 0 else 0.0
    conf = share * float(np.clip(evidence, 0.0, 1.0))
    return {"lat": c_lat, "lon": c_lon, "confidence": round(conf, 4), "support": int(near.sum())}
