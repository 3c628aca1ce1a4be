"""A session's sequence estimate: one query's shortlist added to its history, then matched.

Runs in the request's worker thread, holding the session (``store.hold``: its lock, or with
several processes the shared store's transaction), so requests to one session are serialised. The costs are the squared retrieval-descriptor distances of the shortlist (the
fused ones for a temporal-window ensemble); see ``docs/sequences.md``.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from evpr.confidence import estimate_location
from evpr.confidence.features import session_features
from evpr.confidence.served import fix_decision
from evpr.core.errors import EvprError
from evpr.sequence import Observation, SequenceParams, rank_last
from service.resources import Resources
from service.sessions import SessionStore


class SessionOrderError(EvprError):
    """A query older than the session's last one (answered 409)."""


def resolve_method(method: str, res: Resources) -> str:
    """``auto`` -> ``seqslam`` where the index records a route order, else ``hmm``; an explicit
    ``seqslam`` on an index without one is an error (422)."""
    has_order = res.index.route_order() is not None
    if method == "auto":
        return "seqslam" if has_order else "hmm"
    if method == "seqslam" and not has_order:
        raise EvprError(
            "sequence_method 'seqslam' needs an index with a route order (built from a dataset, "
            "or from a CSV with a route column); use 'hmm' or 'auto'"
        )
    return method


def observation(res: Resources, t_end_us: int, dist: np.ndarray, ids: np.ndarray) -> Observation:
    """The shortlist as an :class:`Observation` (positions from the index's route order)."""
    ids = np.asarray(ids, dtype=np.int64)
    order = res.index.route_order()
    routes = positions = None
    if order is not None:
        routes, positions = order[0][ids], order[1][ids]
    return Observation(
        t_s=t_end_us / 1e6,
        ids=ids,
        latlon=res.index.locations()[ids],
        cost=np.asarray(dist, dtype=np.float64),
        positions=positions,
        routes=routes,
    )


def sequence_step(
    res: Resources,
    store: SessionStore,
    session_id: str,
    obs: Observation,
    *,
    length: int,
    method: str,
    params: SequenceParams,
    top_k: int,
    costs: str = "distance",
    fix_threshold: float | None = None,
) -> dict:
    """Add ``obs`` to the session and match its last ``length`` queries; the ``sequence`` block
    of the answer (``service.schemas.SequenceOut``).

    Raises:
        SessionOrderError: ``obs`` is older than the session's last query.
    """
    index_id = res.index_info()["id"]
    with store.hold(session_id) as (session, new):
        if session.index_id != index_id:  # a reload to another index: rows mean other images
            session.history.clear()
            session.trail.clear()
            session.index_id = index_id
        if session.history and obs.t_s < session.history[-1].t_s:
            last_us = int(round(session.history[-1].t_s * 1e6))
            raise SessionOrderError(
                f"session {session_id!r}: t_end_us {int(round(obs.t_s * 1e6))} is before its "
                f"last query ({last_us}); send queries in time order, or reset the session "
                f"(DELETE /sessions/{session_id})"
            )
        session.history.append(obs)
        session.queries += 1
        queries = session.queries
        history = list(session.history)[-length:]
        order, prob = rank_last(history, params, method)
        ranked = obs.latlon[order]  # the belief pooled within 35 m of the most probable place
        pooled = estimate_location(ranked[:, 0], ranked[:, 1], prob[order], evidence=1.0)
        loc = {k: pooled[k] for k in ("lat", "lon", "confidence")}
        fix = _sequence_fix(res, history, prob, params, method, costs, fix_threshold)
        loc["p_correct"] = fix.pop("p_correct")
        if session.trail.maxlen != store.history:
            session.trail = deque(session.trail, maxlen=store.history)
        session.trail.append(
            (
                int(round(obs.t_s * 1e6)),
                float(loc["lat"]),
                float(loc["lon"]),
                float(loc["confidence"]),
            )
        )
    top = order[:top_k]
    meta = res.index.metadata(obs.ids[top])
    matches = [
        {
            "rank": r,
            "id": str(m["id"]),
            "lat": float(m["lat"]),
            "lon": float(m["lon"]),
            "probability": float(min(1.0, prob[i])),
        }
        for r, (i, m) in enumerate(zip(top, meta, strict=True), start=1)
    ]
    return {
        "session": session_id,
        "new": bool(new and queries == 1),
        "method": method,
        "length": len(history),
        "queries": queries,
        "location": loc,
        **fix,
        "matches": matches,
    }


def _sequence_fix(
    res: Resources,
    history: list[Observation],
    prob: np.ndarray,
    params: SequenceParams,
    method: str,
    costs: str,
    fix_threshold: float | None,
) -> dict:
    """:func:`~evpr.confidence.served.fix_decision` of a sequence estimate (``prob``: the
    belief in the last query's candidates), its ``p_correct`` from the model's sequence
    calibrator of ``method`` on ``costs``."""
    cal, why = res.models.calibration.session(method, costs)
    if cal is None:
        return fix_decision(None, None, why)
    x = session_features(history, prob, params, method)
    return fix_decision(
        cal.predict(x), fix_threshold if fix_threshold is not None else cal.threshold, None
    )
