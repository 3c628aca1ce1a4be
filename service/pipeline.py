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

from evpr.errors import EvprError, IndexError_
from evpr.events.edges import edge_costs, frame_edges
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
    edge_weight: float = 0.0,
) -> dict:
    """Run the pipeline; returns the response dict (see ``service.schemas.LocalizeOut``).

    ``distance_weight``, ``edge_weight``: re-ranked candidates are ordered by ``logit - w *
    (retrieval_distance + edge_weight * edge_cost)`` (:func:`evpr.scoring.rerank_order`; w =
    0: the classifier's order; the edge cost only where ``res.edges``).

    Raises:
        evpr.errors.EmptyWindowError: the chosen window holds no usable events.
    """
    return localize_with_shortlist(
        res,
        stream,
        opts,
        top_k=top_k,
        rerank_depth=rerank_depth,
        distance_weight=distance_weight,
        edge_weight=edge_weight,
    )[0]


class WindowTooDenseError(EvprError):
    """More events per second in the window than ``EVPR_MAX_EVENTS_PER_S`` (answered 413)."""


def _frames(
    res: Resources, stream: EventStream, opts: LocalizeOptions, max_events_per_s: float = 0.0
) -> tuple[np.ndarray, int, list[int], int]:
    """Event frames of the request's windows, all ending at the same time.

    Returns:
        ``(frames uint8 (W, H, W_px), t_end_us, lengths_us, events)``: one frame per window
        length (``windows_ms``, else ``window_ms``, else the model's 25 ms), and the events in
        the longest window (after sensor mapping).
    """
    if opts.windows_ms:
        lengths = [max(1, int(round(w * 1000))) for w in opts.windows_ms]
    elif opts.window_ms is not None:
        lengths = [max(1, int(round(opts.window_ms * 1000)))]
    else:
        lengths = [int(res.frame_config.window_us)]
    t_end = int(opts.t_end_us) if opts.t_end_us is not None else int(stream.t_last_us)
    longest = max(lengths)
    events = stream.window(t_end - longest, t_end).events
    rate = len(events) / (longest / 1e6)
    if max_events_per_s and rate > max_events_per_s:
        raise WindowTooDenseError(
            f"{len(events)} events in {longest / 1e3:g} ms is {rate:.3g} events/s, above the "
            f"limit of {max_events_per_s:.3g} (EVPR_MAX_EVENTS_PER_S)"
        )
    fw, fh = res.frame_grid
    if (stream.width, stream.height) != (fw, fh):
        events = map_to_grid(events, stream.width, stream.height, fw, fh)
    frames = []
    for length in lengths:
        ev = events if length == longest else events[events["t"] > t_end - length]
        cfg = replace(res.frame_config, window_us=length)
        frames.append(event_frame(ev, fw, fh, config=cfg, t_end_us=t_end))
    return np.stack(frames), t_end, lengths, int(len(events))


def localize_with_shortlist(
    res: Resources,
    stream: EventStream,
    opts: LocalizeOptions,
    *,
    top_k: int,
    rerank_depth: int,
    distance_weight: float = 0.0,
    shortlist: int = 0,
    max_events_per_s: float = 0.0,
    rerank_shortlist: bool = False,
    edge_weight: float = 0.0,
) -> tuple[dict, np.ndarray, np.ndarray]:
    """:func:`localize`, also returning the shortlist and its costs for sequence matching.

    Several window lengths (``opts.windows_ms``) are a temporal-window ensemble: the descriptor
    distance of a database image is the mean of its squared distances to the windows'
    descriptors (searched exactly as one query, the windows' mean descriptor, plus the
    descriptors' variance), and the re-rank logit is the mean of the windows' logits.

    Args:
        shortlist: also retrieve at least this many candidates (0: only what ranking needs).
        max_events_per_s: refuse a window denser than this (:class:`WindowTooDenseError`; 0:
            no limit).
        rerank_shortlist: when the request re-ranks and ``distance_weight`` > 0, score the
            whole shortlist with the classifier, and return its fused costs ``distance -
            logit / distance_weight`` (the fused score over ``-distance_weight``, in distance
            units) instead of the distances (``docs/sequences.md``, "Costs").
        edge_weight: the edge check's weight in the fused score (``evpr.events.edges``; with
            ``distance_weight`` > 0 and an index whose edge maps fit, ``res.edges``): the
            candidates' edge costs, in pixels, are added to their distances times it (and to
            the fused costs of the shortlist).

    Returns:
        ``(response dict, costs float64 (S,), ids int64 (S,))``: the shortlist in retrieval
        order, before re-ranking (S = the candidates retrieved), with its squared retrieval
        distances, or the fused costs (``rerank_shortlist``).
    """
    if opts.rerank is None:  # service.app._options resolves it (request, settings, model.json)
        raise ValueError("localize: opts.rerank must be resolved to true or false")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    frames, t_end, lengths, n_events = _frames(res, stream, opts, max_events_per_s)
    t1 = time.perf_counter()
    timings["frame"] = (t1 - t0) * 1e3

    retr, cls = res.models.embed_event_frames(frames)
    query = retr.mean(axis=0, keepdims=True) if len(frames) > 1 else retr
    spread = float(((retr - query) ** 2).sum(axis=1).mean()) if len(frames) > 1 else 0.0
    t2 = time.perf_counter()
    timings["embed"] = (t2 - t1) * 1e3

    n = len(res.index)
    if n == 0:
        raise IndexError_(f"the index {res.index_dir} is empty")
    depth = min(max(top_k, rerank_depth) if opts.rerank else top_k, n)
    depth = min(max(depth, shortlist), n)
    dist, ids = res.index.search(np.ascontiguousarray(query, dtype=np.float32), depth)
    dist, ids = dist[0] + np.float32(spread), ids[0]
    keep = ids >= 0
    dist, ids = dist[keep], ids[keep]
    if len(ids) == 0:
        raise IndexError_(f"the index {res.index_dir} returned no candidates")
    short_dist, short_ids = dist, ids
    t3 = time.perf_counter()
    timings["search"] = (t3 - t2) * 1e3

    scores = edge = None
    short_cost = short_dist.astype(np.float64)
    if opts.rerank and len(ids):
        k = min(len(ids), max(top_k, rerank_depth))
        fuse = rerank_shortlist and distance_weight > 0
        scored = len(short_ids) if fuse else k  # the shortlist starts with the k re-ranked
        cand = res.index.cls_features(short_ids[:scored])
        all_logits = np.mean(
            [np.asarray(res.models.rerank(c, cand), dtype=np.float64) for c in cls], axis=0
        )
        all_edge = None
        if edge_weight > 0 and distance_weight > 0 and res.edges:
            cfg = res.models.edge_config
            q_edges = np.stack([frame_edges(f, cfg) for f in frames])  # one per window
            all_edge = edge_costs(q_edges, res.index.edges(short_ids[:scored]), cfg)
        if fuse:
            extra = 0.0 if all_edge is None else float(edge_weight) * all_edge[: len(short_ids)]
            short_cost = short_cost + extra - all_logits[: len(short_ids)] / float(distance_weight)
        dist, ids, logits = dist[:k], ids[:k], all_logits[:k]
        edge = None if all_edge is None else all_edge[:k]
        scores = _sigmoid(logits)
        order = rerank_order(logits, dist, distance_weight, edge, edge_weight)
        dist, ids, scores = dist[order], ids[order], scores[order]
        edge = None if edge is None else edge[order]
    t4 = time.perf_counter()
    timings["rerank"] = (t4 - t3) * 1e3

    dist, ids = dist[:top_k], ids[:top_k]
    scores = scores[:top_k] if scores is not None else None
    edge = edge[:top_k] if edge is not None else None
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
                "edge_cost": float(edge[rank - 1]) if edge is not None else None,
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

    window = {
        "t_start_us": t_end - max(lengths),
        "t_end_us": t_end,
        "events": n_events,
        "events_received": int(len(stream)),
        "lengths_ms": [v / 1e3 for v in lengths],
    }
    out = {
        "matches": matches,
        "location": location,
        "window": window,
        "timings_ms": timings,
        "model": res.model_info(),
        "index": res.index_info(),
    }
    if opts.return_frame:  # the frame of the first window length
        ok, png = cv2.imencode(".png", frames[0])
        out["frame_png_base64"] = base64.b64encode(png.tobytes()).decode("ascii") if ok else None
    return out, short_cost, short_ids
