"""What a session adds to a request, and what a session keeps in memory.

In one process, on the same windows, models and index, ``POST /localize`` requests (packed
body, through the real app with FastAPI's ``TestClient``, no socket) are sent alternately as a
single burst and in a session, so that the machine's drift hits every row alike. Each row: the
median request time and the median added time against the single-burst requests measured
beside it (pair by pair). The ``re-ranked:`` rows re-rank both requests of a pair at the
served depth; the session's also scores its whole shortlist for the fused costs when the models
have a fused weight (the ``costs`` column says which the session used). Then the memory of a
session's history, in bytes per entry
(``tracemalloc`` over 1,000 entries of ``EVPR_SEQUENCE_DEPTH`` candidates, as the service keeps
them).

Goal (issue 12): a request in a session costs within 1 ms of a single-burst request.

    .venv/bin/python benchmarks/bench_sessions.py --models demo/models --index demo/index \
        [--dataset demo/data] [--requests 200]

Without ``--models/--index`` a randomly initialised ``--preset`` (default lite) network is
exported and a ``--db-size`` image index built in a scratch directory (needs the train extra).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_service import add_artifact_args, load_or_build  # noqa: E402

OCTET = "application/octet-stream"


def _history_bytes(res, depth: int, method: str, entries: int = 1000) -> float:
    """Bytes per history entry: ``entries`` observations of ``depth`` candidates appended to a
    session and matched (sequence 10) as the service does, so the caches that ``method`` fills
    (unit vectors, transitions, SeqSLAM's lookup tables) are counted."""
    from evpr.sequence import SequenceParams, rank_last
    from service.sessions import SessionStore
    from service.tracking import observation

    n = len(res.index)
    rng = np.random.default_rng(0)
    res.index.locations(), res.index.route_order()  # cached once per index, not per entry
    store = SessionStore(1, entries, 600.0)
    session, _ = store.acquire("mem")
    params = SequenceParams()
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for i in range(entries):
        ids = rng.choice(n, size=min(depth, n), replace=False)
        dist = np.sort(rng.random(len(ids))).astype(np.float32)
        session.history.append(observation(res, 1000 * i, dist, ids))
        rank_last(list(session.history)[-10:], params, method)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    total = sum(s.size_diff for s in after.compare_to(before, "filename"))
    return total / entries


def defaults_of(res) -> tuple[int, float]:
    """The re-ranking depth and fused weight the service uses with these models."""
    from service.app import default_rerank_depth, rerank_distance_weight
    from service.settings import Settings

    return default_rerank_depth(Settings(), res), rerank_distance_weight(Settings(), res)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_artifact_args(ap)
    ap.add_argument("--requests", type=int, default=200, help="requests per row (>= 1)")
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--ort-threads", type=int, default=None)
    ap.add_argument(
        "--shared",
        action="store_true",
        help="sessions in the SQLite store that evpr serve --processes N shares",
    )
    args = ap.parse_args(argv)
    if args.requests < 1:
        ap.error("--requests must be at least 1")

    from fastapi.testclient import TestClient

    from evpr.events.types import EVENT_DTYPE
    from service.app import create_app
    from service.settings import Settings

    models, index, res, windows, source, scratch = load_or_build(args, "bench-sessions-")
    defaults = Settings()
    shared = tempfile.TemporaryDirectory(prefix="bench-sessions-shared-") if args.shared else None
    settings = Settings(
        models_dir=models,
        index_dir=index,
        default_rerank=False,
        session_history=50,  # room for the sequence-50 row
        shared_dir=Path(shared.name) if shared else None,
    )
    app = create_app(settings, resources=res)
    order = res.index.route_order() is not None
    print(
        f"models {models} ({res.models.identity.get('preset')}, {res.models.precision}), index "
        f"{index} ({len(res.index)} images, {res.index.factory}, route order: {order}); "
        f"{source}; {os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f}); "
        f"sequence depth {settings.sequence_depth}; sessions "
        f"{'in the shared SQLite store' if shared else 'in memory'}"
    )
    bodies = []
    for w in windows:
        body = np.ascontiguousarray(w.events, EVENT_DTYPE).tobytes()
        bodies.append((body, int(w.t_last_us), w.width, w.height))
    rr = {"rerank": "true"}
    rows = [  # (name, single-burst options, the session's options)
        ("session, hmm, sequence 10", {}, {"sequence_method": "hmm", "sequence": 10}),
        ("session, seqslam, sequence 10", {}, {"sequence_method": "seqslam", "sequence": 10}),
        ("session, seqslam, sequence 50", {}, {"sequence_method": "seqslam", "sequence": 50}),
        # both re-ranked at the served depth; the session also scores its whole shortlist
        # when the model has a fused weight (its costs: see the costs column)
        ("re-ranked: session, seqslam, sequence 10", rr, {**rr, "sequence_method": "seqslam",
                                                           "sequence": 10}),
        ("re-ranked: session, hmm, sequence 10", rr, {**rr, "sequence_method": "hmm",
                                                       "sequence": 10}),
    ]  # fmt: skip
    if not order:
        rows = [r for r in rows if "seqslam" not in r[0]]
    with TestClient(app) as c:
        costs: dict[str, str] = {}

        def post(i: int, extra: dict) -> float:
            body, t_end, w, h = bodies[i % len(bodies)]
            params = {"width": w, "height": h, "top_k": args.top_k, "t_end_us": t_end, **extra}
            t0 = time.perf_counter()
            r = c.post("/localize", content=body, params=params, headers={"content-type": OCTET})
            dt = (time.perf_counter() - t0) * 1e3
            if r.status_code != 200:
                raise SystemExit(f"request failed: {r.status_code} {r.text}")
            if "session" in extra:
                costs[extra["session"]] = r.json()["sequence"].get("costs", "distance")
            return dt

        for i in range(10):  # warm-up
            post(i, {})
        table = []
        for name, one, extra in rows:
            single, sess, added = [], [], []
            session = f"bench-{len(table)}"
            for i in range(args.requests):
                if i % len(bodies) == 0:  # the windows start over: time goes back, start afresh
                    c.delete(f"/sessions/{session}")
                a = post(i, one)
                b = post(i, {"session": session, **extra})
                single.append(a)
                sess.append(b)
                added.append(b - a)
            row = (name, costs[session], statistics.median(single), statistics.median(sess))
            table.append((*row, added))
    depth, weight = defaults_of(res)
    print(
        f"\n{args.requests} request pairs per row, top_k {args.top_k}; re-ranked rows: depth "
        f"{depth}, fused weight {weight:g}\n"
    )
    print(
        "| request | costs | single burst ms (median) | in a session ms (median) "
        "| added ms (median) |"
    )
    print("|---|---|---:|---:|---:|")
    for name, cost, a, b, added in table:
        print(f"| {name} | {cost} | {a:.2f} | {b:.2f} | {statistics.median(added):+.2f} |")
    hist, most = defaults.session_history, defaults.max_sessions
    print(f"\nmemory per history entry ({settings.sequence_depth} candidates), and at the defaults")
    print(f"(EVPR_SESSION_HISTORY={hist}, EVPR_MAX_SESSIONS={most}):\n")
    print("| method | bytes per entry | a full session | all sessions full |")
    print("|---|---:|---:|---:|")
    for method in ("hmm", "seqslam") if order else ("hmm",):
        per = _history_bytes(res, settings.sequence_depth, method)
        print(
            f"| {method} | {per:,.0f} | {per * hist / 1024:,.1f} KiB "
            f"| {per * hist * most / 2**20:,.1f} MiB |"
        )
    if scratch is not None:
        scratch.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
