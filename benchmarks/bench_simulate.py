"""Time the synthetic route and check its difficulty; prints two tables.

    .venv/bin/python benchmarks/bench_simulate.py [--preset tiny|demo] [--workers W] [--out DIR] [--keep]

1. Generation time of the preset (wall and CPU seconds, per sample), with the load average of
   the machine (the time depends on what else runs on it), and the CPU time / 2: an estimate
   of the wall time on two idle cores (on a shared machine, measure with ``taskset -c 0`` and
   ``--workers 1``).
2. The model-free proxy (:mod:`evpr.datasets.simulate.proxy`): Recall@1/5 of nearest
   neighbours on patch-normalised thumbnails against the daytime test split, per modality and
   traverse -- the shape of the paper's Table II (RGB falls at night, event frames do not).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "demo"])
    ap.add_argument(
        "--out", type=Path, default=None, help="dataset directory (default: a temp dir)"
    )
    ap.add_argument("--keep", action="store_true", help="keep the generated dataset")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: CPUs)")
    args = ap.parse_args()

    from evpr.datasets.format import Dataset
    from evpr.datasets.simulate import simulate
    from evpr.datasets.simulate.proxy import format_table, proxy_table

    tmp = None
    out = args.out
    if out is None:
        tmp = Path(tempfile.mkdtemp(prefix="bench_simulate_"))
        out = tmp / args.preset
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    simulate(out, preset=args.preset, seed=0, overwrite=True, workers=args.workers)
    wall, cpu_parent = time.perf_counter() - t0, time.process_time() - c0
    cpu_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
    ds = Dataset.open(out)
    n = sum(len(ds.samples(t)) for t in ds.traverses)
    print(
        "| preset | samples | wall s | CPU s (all processes) | CPU / 2 (2-core estimate) s "
        "| CPU ms / sample | load avg |"
    )
    print("|---|---|---|---|---|---|---|")
    cpu = cpu_parent + cpu_children
    print(
        f"| {args.preset} | {n} | {wall:.1f} | {cpu:.1f} | {cpu / 2:.1f} | {1000 * cpu / n:.0f} | "
        f"{load0:.1f} -> {os.getloadavg()[0]:.1f} |"
    )
    print()
    print(format_table(proxy_table(out)))
    if tmp is not None and not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
