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

from evpr.confidence.features import SHORTLIST
from evpr.core.errors import EvprError, IndexDirError
from evpr.core.scoring import fused_costs
from evpr.events.frame import event_frame
from evpr.events.geometry import map_to_grid
from evpr.events.types import EventStream
from service.resources import Resources
from service.schemas import LocalizeOptions
from service.shortlist import (
    burst_p_correct,
    score_shortlist,
    served_order,
    top_matches,
)

#: Retrieval candidates always searched, whatever ``top_k``: the distance-ratio test of
#: ``p_correct`` compares the answer with the best candidate two radii away, in the shortlist
#: its calibrators were fitted on (:data:`evpr.confidence.features.SHORTLIST`).
CALIBRATION_DEPTH = SHORTLIST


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
    (retrieval_distance + edge_weight * edge_cost)`` (:func:`evpr.core.scoring.rerank_order`; w =
    0: the classifier's order; the edge cost only where ``res.edges``).

    Raises:
        evpr.core.errors.EmptyWindowError: the chosen window holds no usable events.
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


def _embed(res: Resources, frames: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """The query of one or several windows' frames: ``(descriptor float32 (1, D), spread,
    classification features (W, F))``; several windows search with their mean descriptor,
    the spread (their mean squared distance to it) added to every distance."""
    retr, cls = res.models.embed_event_frames(frames)
    query = retr.mean(axis=0, keepdims=True) if len(frames) > 1 else retr
    spread = float(((retr - query) ** 2).sum(axis=1).mean()) if len(frames) > 1 else 0.0
    return query, spread, cls


def _search(
    res: Resources, query: np.ndarray, spread: float, depth: int
) -> tuple[np.ndarray, np.ndarray]:
    """The index's first ``depth`` candidates: ``(squared distances float64 (S,), ids int64
    (S,))``, padding dropped."""
    dist, ids = res.index.search(np.ascontiguousarray(query, dtype=np.float32), depth)
    dist, ids = dist[0] + np.float32(spread), ids[0]
    keep = ids >= 0
    if not keep.any():
        raise IndexDirError(f"the index {res.index_dir} returned no candidates")
    return dist[keep].astype(np.float64), ids[keep]


def _window_info(stream: EventStream, t_end: int, lengths: list[int], n_events: int) -> dict:
    """The answer's ``window`` block: the span (us) the frames covered and the events used."""
    return {
        "t_start_us": t_end - max(lengths),
        "t_end_us": t_end,
        "events": n_events,
        "events_received": int(len(stream)),
        "lengths_ms": [v / 1e3 for v in lengths],
    }


def _search_depths(
    res: Resources, top_k: int, rerank_depth: int, shortlist: int
) -> tuple[int, int]:
    """``(depth, searched)``: the candidates ranking and a session need (the top-K, the re-ranked
    depth, ``shortlist``), and how many to search for them and for ``p_correct``'s far
    candidate (:data:`CALIBRATION_DEPTH`), each at most the index's size."""
    n = len(res.index)
    if n == 0:
        raise IndexDirError(f"the index {res.index_dir} is empty")
    depth = min(max(top_k, rerank_depth, shortlist), n)
    return depth, min(max(depth, CALIBRATION_DEPTH), n)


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
        order, before re-ranking (S = the candidates ranking and a session need), with its squared retrieval
        distances, or the fused costs (``rerank_shortlist``).
    """
    if opts.rerank is None:  # resolved by service.options.resolve_options
        raise ValueError("localize: opts.rerank must be resolved to true or false")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    frames, t_end, lengths, n_events = _frames(res, stream, opts, max_events_per_s)
    t1 = time.perf_counter()
    timings["frame"] = (t1 - t0) * 1e3

    query, spread, cls = _embed(res, frames)
    t2 = time.perf_counter()
    timings["embed"] = (t2 - t1) * 1e3

    depth, searched = _search_depths(res, top_k, rerank_depth if opts.rerank else 0, shortlist)
    short_dist, short_ids = _search(res, query, spread, searched)
    t3 = time.perf_counter()
    timings["search"] = (t3 - t2) * 1e3

    k = min(len(short_ids), max(top_k, rerank_depth)) if opts.rerank else 0
    fuse = bool(opts.rerank and rerank_shortlist and distance_weight > 0)
    session_n = min(depth, len(short_ids))  # the shortlist a session matches over
    scored = score_shortlist(
        res, frames, cls, short_ids, max(session_n, k) if fuse else k, distance_weight, edge_weight
    )
    short_cost = short_dist[:session_n].astype(np.float64)
    if fuse:
        edge = None if scored.edge is None else scored.edge[:session_n]
        short_cost = fused_costs(
            scored.logits[:session_n], short_cost, distance_weight, edge, edge_weight
        )
    order = served_order(scored, short_dist, k, distance_weight, edge_weight)
    t4 = time.perf_counter()
    timings["rerank"] = (t4 - t3) * 1e3

    matches, location = top_matches(res, short_ids, short_dist, scored, order[:top_k], opts)
    t5 = time.perf_counter()
    answer = int(order[0])
    fix = burst_p_correct(
        res, scored, short_dist, short_ids, k, answer, distance_weight, edge_weight, opts
    )
    location["p_correct"] = fix.pop("p_correct")
    timings["calibration"] = (time.perf_counter() - t5) * 1e3
    timings["pipeline"] = (time.perf_counter() - t0) * 1e3

    window = _window_info(stream, t_end, lengths, n_events)
    out = {
        "matches": matches,
        "location": location,
        **fix,
        "window": window,
        "timings_ms": timings,
        "model": res.model_info(),
        "index": res.index_info(),
    }
    if opts.return_frame:  # the frame of the first window length
        ok, png = cv2.imencode(".png", frames[0])
        out["frame_png_base64"] = base64.b64encode(png.tobytes()).decode("ascii") if ok else None
    return out, short_cost, short_ids[:session_n]
