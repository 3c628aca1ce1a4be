"""The demo's replay: every test-split event query of a dataset sent to a running service.

Shared by ``make demo`` (:mod:`evpr.demo`), its map-scale step (:mod:`evpr.demo.map_scale`)
and ``benchmarks/bench_map_scale.py``: Recall@N and latency per traverse over HTTP, with
:class:`evpr.client.Localizer`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from evpr.core.geo import MATCH_RADIUS_M, distance_m
from evpr.datasets.format import Dataset

log = logging.getLogger("evpr.demo")

RADIUS_M = MATCH_RADIUS_M  # one radius: evpr.core.geo (paper, Sec. IV-C)
RECALL_N = (1, 5, 10)


def replay(
    dataset: Path,
    url: str,
    *,
    top_k: int = 10,
    window_us: int = 25_000,
    rerank: bool = True,
    sequence: int | None = None,
    **options,
) -> dict:
    """Send every test-split event query of every traverse; Recall@N and latency per traverse.

    ``rerank``: the service re-ranks its retrieval candidates with the classifier (the hybrid
    method, at the service's default depth) or returns the retrieval order.
    ``sequence``: each traverse is one session, its queries sent in time order, and the recall
    is that of the sequence estimate over up to ``sequence`` queries (``docs/sequences.md``).
    Other ``options`` (e.g. ``windows_ms``) go to every request.
    """
    from evpr.client import Localizer, LocalizerError

    ds = Dataset.open(dataset)
    report: dict = {"traverses": {}, "radius_m": RADIUS_M}
    all_latency: list[float] = []
    costs: set[str] = set()  # what the sessions' answers say they matched on
    with Localizer(url) as client:
        for trav in ds.traverses:
            samples = ds.samples(trav, split="test")
            archive = ds.events(trav)
            hits = np.zeros(len(RECALL_N))
            latency, server_ms, errors = [], [], 0
            answers: list[dict] = []
            session = f"demo-{trav}-{time.time_ns()}" if sequence else None
            seq = {"session": session, "sequence": sequence} if sequence else {}
            seq.update(options)
            for s in sorted(samples, key=lambda s: s.t_us):
                longest = max(options.get("windows_ms") or [window_us / 1e3])
                window = archive.event_window(s.t_us, max(window_us, int(longest * 1000)))
                t0 = time.perf_counter()
                try:
                    res = client.localize(
                        window, top_k=top_k, t_end_us=s.t_us, rerank=rerank, **seq
                    )
                except LocalizerError as exc:
                    errors += 1
                    log.warning("%s sample %d: %s", trav, s.index, exc)
                    continue
                latency.append((time.perf_counter() - t0) * 1e3)
                server_ms.append(res.timings_ms.get("total", float("nan")))
                if sequence:
                    costs.add(res.sequence.costs)
                ranked = res.sequence.matches if sequence else res.matches
                d = np.array([distance_m(s.lat, s.lon, m.lat, m.lon) for m in ranked])
                for i, n in enumerate(RECALL_N):
                    hits[i] += bool((d[:n] <= RADIUS_M).any())
                answers.append(_answer(res, s, bool(sequence)))
            report["traverses"][trav] = {
                "queries": len(samples),
                "errors": errors,
                **{
                    f"recall@{n}": float(hits[i] / max(len(samples), 1))
                    for i, n in enumerate(RECALL_N)
                },
                "latency_ms_p50": float(np.percentile(latency, 50)) if latency else None,
                "latency_ms_p95": float(np.percentile(latency, 95)) if latency else None,
                "server_ms_p50": float(np.nanpercentile(server_ms, 50)) if server_ms else None,
                "answered": len(latency),
                "answers": answers,
            }
            all_latency += latency
    if sequence:
        report["length"] = int(sequence)
        report["session"] = "one per traverse, queries in time order"
        report["costs"] = "/".join(sorted(costs)) or None
    report["latency_ms_p50"] = float(np.percentile(all_latency, 50)) if all_latency else None
    report["latency_ms_p95"] = float(np.percentile(all_latency, 95)) if all_latency else None
    return report


def _answer(res, sample, sequence: bool) -> dict:
    """One answer's ``p_correct``, old confidence, fix and whether its estimate lies within
    the radius."""
    est = res.sequence if sequence else res.location
    fix = res.sequence.fix if sequence else res.fix
    return {
        "p_correct": est.p_correct,
        "confidence": float(est.confidence),
        "fix": bool(fix.fix),
        "right": bool(distance_m(sample.lat, sample.lon, est.lat, est.lon) <= RADIUS_M),
    }


def mean_over_traverses(report: dict, key: str = "recall@1") -> float:
    """The mean of ``key`` over a :func:`replay` report's traverses (each traverse counts
    once, as the demo's tables average them)."""
    return float(np.mean([t[key] for t in report["traverses"].values()]))
