"""From sequence matching to a ranked list and a location estimate."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evpr.datasets.geo import MATCH_RADIUS_M, distance_m
from evpr.sequence.hmm import forward_filter
from evpr.sequence.observation import Observation
from evpr.sequence.params import METHODS, SequenceParams
from evpr.sequence.seqslam import seqslam_scores


def rank_last(
    observations: Sequence[Observation],
    params: SequenceParams = SequenceParams(),
    method: str = "hmm",
) -> tuple[np.ndarray, np.ndarray]:
    """The last observation's candidates ranked by the sequence: ``(order, prob)``.

    Returns:
        order: int (K,) indices into ``observations[-1]``'s candidates, best first (ties keep
            the shortlist order).
        prob: float64 (K,) belief of each candidate (in the candidates' order, sum 1): the HMM
            posterior, or for SeqSLAM ``softmax(-score / temperature)``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown sequence method {method!r} (known: {', '.join(METHODS)})")
    if method == "hmm":
        prob = forward_filter(observations, params).prob
    else:
        s = seqslam_scores(observations, params)
        prob = np.exp(-(s - s.min()) / params.temperature)
        prob = prob / prob.sum()
    order = np.argsort(-prob, kind="stable")
    return order, prob


def estimate(
    latlon: np.ndarray, prob: np.ndarray, radius_m: float = MATCH_RADIUS_M
) -> dict[str, float]:
    """The belief's location: the weighted centroid of the candidates within ``radius_m`` of
    the most probable one, and the belief there.

    Args:
        latlon: (K, 2) candidate positions, degrees; prob: (K,) their belief (sum 1).

    Returns:
        ``{"lat", "lon", "confidence"}``: confidence = the belief within ``radius_m`` of the
        most probable candidate, in [0, 1].
    """
    latlon = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)
    p = np.clip(np.asarray(prob, dtype=np.float64), 0.0, None)
    best = int(np.argmax(p))
    near = distance_m(latlon[best, 0], latlon[best, 1], latlon[:, 0], latlon[:, 1]) <= radius_m
    w = p[near]
    if w.sum() > 0:
        lat, lon = np.average(latlon[near], axis=0, weights=w)
    else:
        lat, lon = latlon[best]
    conf = float(w.sum() / p.sum()) if p.sum() > 0 else 0.0
    return {"lat": float(lat), "lon": float(lon), "confidence": round(min(conf, 1.0), 4)}
