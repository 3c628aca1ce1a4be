"""Throughput of the dataset event archive (events.h5): streaming writes and 25 ms window reads.

Prints a table: events written per second, file size per event, and the latency of a random
25 ms window read (the training / index-building access pattern) through ``EventArchive``.

    .venv/bin/python benchmarks/bench_dataset_archive.py [--events 10000000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from evpr.datasets.format import Dataset
from evpr.datasets.writer import DatasetWriter
from evpr.events.types import make_events

W, H = 346, 260


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=10_000_000)
    ap.add_argument("--rate", type=float, default=1e6, help="events per second of recording")
    ap.add_argument("--reads", type=int, default=500)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n, chunk = args.events, 1_000_000
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        t_write = 0.0
        with DatasetWriter(root, "bench", (W, H), None) as w:
            tw = w.traverse("daytime")
            t0 = 0
            for lo in range(0, n, chunk):
                m = min(chunk, n - lo)
                dt = rng.exponential(1e6 / args.rate, m)
                t = t0 + np.cumsum(dt).astype(np.int64)
                t0 = int(t[-1])
                ev = make_events(
                    rng.integers(0, W, m), rng.integers(0, H, m), t, rng.integers(0, 2, m)
                )
                s = time.perf_counter()
                tw.append_events(ev)
                t_write += time.perf_counter() - s
            s = time.perf_counter()
        t_write += time.perf_counter() - s
        size = (root / "daytime" / "events.h5").stat().st_size
        ar = Dataset.open(root).events("daytime")
        ends = rng.integers(ar.t_first_us + 25_000, ar.t_last_us, args.reads)
        s = time.perf_counter()
        got = sum(len(ar.event_window(int(e))) for e in ends)
        t_read = (time.perf_counter() - s) / args.reads
    print(
        f"{'events':>12} {'write Mev/s':>12} {'bytes/event':>12} {'25ms read ms':>13} {'events/window':>14}"
    )
    print(
        f"{n:>12,} {n / t_write / 1e6:>12.1f} {size / n:>12.2f} {t_read * 1e3:>13.2f} {got / args.reads:>14.0f}"
    )


if __name__ == "__main__":
    main()
