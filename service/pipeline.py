"""The localisation pipeline of one request (Sec. III-F, "Inference"):

window -> sensor mapping -> distance-surface event frame -> event branch -> FAISS top-K ->
re-rank by the CBP classifier -> location estimate. Pure computation on a :class:`Resources`;
runs in a worker thread, never on the event loop.
"""

from __future__ import annotations

import base64
import time
from dataclasses import replace

import cv2
import numpy as np

from evpr.errors import IndexError_
from evpr.events.frame import event_frame
from evpr.events.geometry import map_to_grid
from evpr.events.types import EventStream
from evpr.scoring import rerank_order
from service.resources import Resources
from service.schemas import LocalizeOptions

#: A retrieved image is a correct match within this distance (paper, Sec. IV-C); the location
#: estimate pools the matches within it of the best one.
RADIUS_M = 35.0


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -60.0, 60.0)))


def _haversine_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    r = 6_371_008.8
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * r * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def estimate_location(
    lat: np.ndarray, lon: np.ndarray, weights: np.ndarray, evidence: float = 1.0
) -> dict:
    """Weighted centroid of the matches within :data:`RADIUS_M` of the best-ranked match.

    Args:
        lat, lon: (K,) positions of the ranked matches (best first), degrees; K >= 1.
        weights: (K,) non-negative evidence per match (re-rank probabilities, or
            ``exp(-(d_i - d_1) / 0.05)`` of the squared retrieval distances).
        evidence: how much the best match itself is believed, in [0, 1] (its re-rank
            probability, or ``max(0, cos)`` of its retrieval descriptor without re-ranking).

    Returns:
        ``{"lat", "lon", "confidence", "support"}``: confidence = (weight share of the matches
        within 35 m of the best one) x ``evidence``; support = how many matches those are
        (the best one included).
    """
    w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    near = _haversine_m(lat[0], lon[0], lat, lon) <= RADIUS_M
    wn = w[near]
    if wn.sum() > 0:
        c_lat = float(np.average(lat[near], weights=wn))
        c_lon = float(np.average(lon[near], weights=wn))
    else:
        c_lat, c_lon = float(lat[0]), float(lon[0])
    share = float(wn.sum() / w.sum()) if w.sum() > 0 else 0.0
    conf = share * float(np.clip(evidence, 0.0, 1.0))
    return {"lat": c_lat, "lon": c_lon, "confidence": round(conf, 4), "support": int(near.sum())}


def localize(
    res: Resources,
    stream: EventStream,
    opts: LocalizeOptions,
    *,
    top_k: int,
    rerank_depth: int,
    distance_weight: float = 0.0,
) -> dict:
    """Run the pipeline; returns the response dict (see ``service.schemas.LocalizeOut``).

    ``distance_weight``: re-ranked candidates are ordered by ``logit - distance_weight *
    retrieval_distance`` (:func:`evpr.scoring.rerank_order`; 0: the classifier's order).

    Raises:
        evpr.errors.EmptyWindowError: the chosen window holds no usable events.
    """
    if opts.rerank is None:  # service.app._options resolves it (request, settings, model.json)
        raise ValueError("localize: opts.rerank must be resolved to true or false")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    if opts.window_ms is not None:
        window_us = max(1, int(round(opts.window_ms * 1000)))
    else:
        window_us = int(res.frame_config.window_us)
    t_end = int(opts.t_end_us) if opts.t_end_us is not None else int(stream.t_last_us)
    win = stream.window(t_end - window_us, t_end)
    events = win.events
    fw, fh = res.frame_grid
    if (stream.width, stream.height) != (fw, fh):
        events = map_to_grid(events, stream.width, stream.height, fw, fh)
    cfg = replace(res.frame_config, window_us=window_us)
    frame = event_frame(events, fw, fh, config=cfg, t_end_us=t_end)
    t1 = time.perf_counter()
    timings["frame"] = (t1 - t0) * 1e3

    retr, cls = res.models.embed_event_frames(frame[None])
    t2 = time.perf_counter()
    timings["embed"] = (t2 - t1) * 1e3

    n = len(res.index)
    if n == 0:
        raise IndexError_(f"the index {res.index_dir} is empty")
    depth = min(max(top_k, rerank_depth) if opts.rerank else top_k, n)
    dist, ids = res.index.search(retr, depth)
    dist, ids = dist[0], ids[0]
    keep = ids >= 0
    dist, ids = dist[keep], ids[keep]
    if len(ids) == 0:
        raise IndexError_(f"the index {res.index_dir} returned no candidates")
    t3 = time.perf_counter()
    timings["search"] = (t3 - t2) * 1e3

    scores = None
    if opts.rerank and len(ids):
        cand = res.index.cls_features(ids)
        logits = np.asarray(res.models.rerank(cls[0], cand), dtype=np.float64)
        scores = _sigmoid(logits)
        order = rerank_order(logits, dist, distance_weight)
        dist, ids, scores = dist[order], ids[order], scores[order]
    t4 = time.perf_counter()
    timings["rerank"] = (t4 - t3) * 1e3

    dist, ids = dist[:top_k], ids[:top_k]
    scores = scores[:top_k] if scores is not None else None
    meta = res.index.metadata(ids)
    matches = []
    for rank, (d, m) in enumerate(zip(dist, meta, strict=True), start=1):
        matches.append(
            {
                "rank": rank,
                "id": str(m["id"]),
                "lat": float(m["lat"]),
                "lon": float(m["lon"]),
                "timestamp": m.get("timestamp"),
                "path": m.get("path"),
                "retrieval_distance": float(d),
                "rerank_score": float(scores[rank - 1]) if scores is not None else None,
            }
        )
    lat = np.array([m["lat"] for m in matches])
    lon = np.array([m["lon"] for m in matches])
    if scores is not None:
        weights, evidence = scores, float(scores[0])
    else:  # softmax-like weights over the squared descriptor distances (0..4 for unit vectors)
        z = -(np.asarray(dist, dtype=np.float64) - float(dist[0])) / 0.05
        weights, evidence = np.exp(z), max(0.0, 1.0 - float(dist[0]) / 2.0)
    location = estimate_location(lat, lon, weights, evidence)
    timings["pipeline"] = (time.perf_counter() - t0) * 1e3

    out = {
        "matches": matches,
        "location": location,
        "window": {
            "t_start_us": t_end - window_us,
            "t_end_us": t_end,
            "events": int(len(events)),
            "events_received": int(len(stream)),
        },
        "timings_ms": timings,
        "model": res.model_info(),
        "index": res.index_info(),
    }
    if opts.return_frame:
        ok, png = cv2.imencode(".png", frame)
        out["frame_png_base64"] = base64.b64encode(png.tobytes()).decode("ascii") if ok else None
    return out
