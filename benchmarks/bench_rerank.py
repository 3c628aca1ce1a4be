"""What re-ranking adds to a request: ``service.pipeline.localize`` with and without it.

In one process, on the same windows, models and index, requests are computed alternately
without re-ranking and re-ranking the top K (K = 5, 10, 20, 30 by default), so that the
machine's drift hits every row alike. The table gives the median request time of each, the
median added time against the retrieval-only requests measured beside them (pair by pair), and
the median of the pipeline's own ``rerank`` stage (candidate features from the memory-mapped
index, the reranker graph, the fused order). With a fused weight and an edge weight (model.json's,
or ``--distance-weight/--edge-weight``) and an index with edge maps, every depth is measured
twice, without and with the edge check (its edge maps read from the index and unpacked, the
query's edges and distance transform, the costs).

Goal (issue 11): re-ranking adds < 2 ms to a ``lite`` request at depth 10.

    .venv/bin/python benchmarks/bench_rerank.py --models demo/models --index demo/index
        [--dataset demo/data] [--depths 5,10,20,30] [--requests 200]
        [--distance-weight W --edge-weight E]   (the fused order with the edge check)

Without ``--models/--index`` a randomly initialised ``--preset`` (default lite) network is
exported and a ``--db-size`` image index built in a scratch directory (weights do not change
the speed; needs the train extra).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_service import add_artifact_args, load_or_build  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_artifact_args(ap)
    ap.add_argument("--depths", default="5,10,20,30")
    ap.add_argument("--requests", type=int, default=200, help="requests per row")
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--ort-threads", type=int, default=None)
    ap.add_argument(
        "--edge-weight",
        type=float,
        default=None,
        help="the edge check's weight (default: model.json's; needs an index with edge maps)",
    )
    ap.add_argument(
        "--distance-weight",
        type=float,
        default=None,
        help="the fused weight (default: model.json's; the edge check needs one > 0)",
    )
    args = ap.parse_args(argv)

    from service.app import rerank_distance_weight, rerank_edge_weight
    from service.pipeline import localize
    from service.schemas import LocalizeOptions
    from service.settings import Settings

    models, index, res, windows, source, scratch = load_or_build(args, "bench-rerank-")
    depths = [int(d) for d in args.depths.split(",")]
    settings = Settings(
        rerank_edge_weight=args.edge_weight, rerank_distance_weight=args.distance_weight
    )
    w = rerank_distance_weight(settings, res)
    ew = rerank_edge_weight(settings, res)
    print(
        f"models {models} ({res.models.identity.get('preset')}, {res.models.precision}), index "
        f"{index} ({len(res.index)} images, {res.index.factory}); {source}; "
        f"{os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f}); fused weight {w:g}, "
        f"edge weight {ew:g}"
    )
    off = LocalizeOptions(rerank=False)
    on = LocalizeOptions(rerank=True)

    def run(opts, depth: int, i: int, edge: float) -> tuple[float, float]:
        t0 = time.perf_counter()
        out = localize(
            res, windows[i % len(windows)], opts, top_k=args.top_k, rerank_depth=depth,
            distance_weight=w, edge_weight=edge,
        )  # fmt: skip
        return (time.perf_counter() - t0) * 1e3, out["timings_ms"]["rerank"]

    # the edge check's rows only where it runs (a fused weight, an edge weight, edge maps)
    variants = {"": 0.0, " + edge check": ew} if ew and w else {"": 0.0}
    for d in depths:  # warm-up: every graph shape once
        for e in variants.values():
            run(on, d, 0, e)
    run(off, depths[0], 0, 0.0)
    base: list[float] = []
    rows = {(d, v): {"lat": [], "added": [], "stage": []} for d in depths for v in variants}
    for i in range(args.requests):
        b, _ = run(off, depths[0], i, 0.0)
        base.append(b)
        for d in depths:
            for v, e in variants.items():
                t, st = run(on, d, i, e)
                rows[(d, v)]["lat"].append(t)
                rows[(d, v)]["added"].append(t - b)
                rows[(d, v)]["stage"].append(st)

    print("\n| request | n | p50 ms | added ms (p50, paired) | rerank stage ms (p50) |")
    print("|---|---:|---:|---:|---:|")
    print(f"| retrieval only | {len(base)} | {statistics.median(base):.2f} | - | - |")
    for (d, v), r in rows.items():
        print(
            f"| re-rank top {d}{v} | {len(r['lat'])} | {statistics.median(r['lat']):.2f} | "
            f"{statistics.median(r['added']):+.2f} | {statistics.median(r['stage']):.2f} |"
        )
    for v in variants:
        if (10, v) in rows:
            added = statistics.median(rows[(10, v)]["added"])
            verdict = "PASS" if added < 2 else "FAIL"
            print(f"\nre-ranking the top 10{v} adds {added:.2f} ms -> {verdict} (< 2 ms)")
    if scratch:
        scratch.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
