"""What ``p_correct`` adds to a request: ``service.pipeline.localize`` with and without it.

In one process, on the same windows, models and index, each request is computed twice in a
row, once with the model's calibrators and once with none (the models as an older
``model.json`` without ``calibration`` serves them), in the retrieval order and re-ranked at
the model's depth and weights. The table gives the median request time of each, the median
added time (pair by pair), and the median of the pipeline's own ``calibration`` stage (the
features, the far competitor's re-rank score when the re-ranked candidates hold none, the
logistic calibrator, the fix decision).

Goal (issue 31): ``p_correct`` adds < 0.5 ms to a request.

    .venv/bin/python benchmarks/bench_confidence.py --models demo/models --index demo/index
        [--dataset demo/data] [--requests 200]

Without ``--models/--index`` a randomly initialised ``--preset`` network is exported and an
index built in a scratch directory; its calibrators are then fitted on random features (the
cost of a logistic calibrator does not depend on its coefficients).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_service import add_artifact_args, load_or_build  # noqa: E402


def _random_calibration(res):
    """Calibrators on random features at the model's served weights (speed only)."""
    from evpr.confidence import BURST_RERANK, BURST_RETRIEVAL, fit_with_threshold
    from evpr.confidence.served import Calibration

    rng = np.random.default_rng(0)
    policy = {
        "depth": res.models.rerank_depth or 10,
        "distance_weight": res.models.rerank_distance_weight,
        "edge_weight": res.models.rerank_edge_weight if res.edges else 0.0,
    }

    def fit(names):
        x = rng.normal(size=(200, len(names)))
        return fit_with_threshold(x, rng.random(200) < 0.5, names, info={"policy": policy})

    return Calibration(fit(BURST_RETRIEVAL), fit(BURST_RERANK), reason=None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_artifact_args(ap)
    ap.add_argument("--requests", type=int, default=200, help="request pairs per row")
    ap.add_argument("--top-k", type=int, default=10)
    ap.add_argument("--ort-threads", type=int, default=None)
    args = ap.parse_args(argv)

    from evpr.confidence.served import Calibration
    from service.app import default_rerank_depth, rerank_distance_weight, rerank_edge_weight
    from service.pipeline import localize
    from service.schemas import LocalizeOptions
    from service.settings import Settings

    models, index, res, windows, source, scratch = load_or_build(args, "bench-confidence-")
    calibrated = res.models.calibration
    if calibrated.reason:
        calibrated, source = _random_calibration(res), source + "; calibrators on random data"
    s = Settings()
    depth, w, ew = (
        default_rerank_depth(s, res),
        rerank_distance_weight(s, res),
        rerank_edge_weight(s, res),
    )
    print(
        f"models {models} ({res.models.identity.get('preset')}, {res.models.precision}), index "
        f"{index} ({len(res.index)} images); {source}; {os.cpu_count()} CPUs (load average "
        f"{os.getloadavg()[0]:.1f}); re-ranking the top {depth}, fused weight {w:g}, edge {ew:g}"
    )

    def run(rerank: bool, cal: Calibration, i: int) -> tuple[float, float]:
        res.models.__dict__["calibration"] = cal  # the cached property's slot
        t0 = time.perf_counter()
        out = localize(
            res, windows[i % len(windows)], LocalizeOptions(rerank=rerank), top_k=args.top_k,
            rerank_depth=depth, distance_weight=w, edge_weight=ew,
        )  # fmt: skip
        return (time.perf_counter() - t0) * 1e3, out["timings_ms"]["calibration"]

    none = Calibration()
    rows = {}
    for rerank in (False, True):
        for cal in (none, calibrated):  # warm-up
            run(rerank, cal, 0)
        base, with_p, added, stage = [], [], [], []
        for i in range(args.requests):
            b, _ = run(rerank, none, i)
            t, st = run(rerank, calibrated, i)
            base.append(b)
            with_p.append(t)
            added.append(t - b)
            stage.append(st)
        rows["re-ranked" if rerank else "retrieval order"] = (base, with_p, added, stage)
    res.models.__dict__["calibration"] = calibrated

    print("\n| request | n | p50 ms without | p50 ms with p_correct | added ms (p50, paired) "
          "| calibration stage ms (p50) |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|")
    for name, (base, with_p, added, stage) in rows.items():
        print(
            f"| {name} | {len(base)} | {statistics.median(base):.2f} | "
            f"{statistics.median(with_p):.2f} | {statistics.median(added):+.2f} | "
            f"{statistics.median(stage):.3f} |"
        )
    worst = max(statistics.median(r[2]) for r in rows.values())
    print(
        f"\np_correct adds at most {worst:.2f} ms -> {'PASS' if worst < 0.5 else 'FAIL'} (< 0.5 ms)"
    )
    if scratch:
        scratch.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
