"""Memory of reading one window from a long recording: peak RSS against file size (#15).

Writes Prophesee RAW EVT 2.0 files of the given sizes (default 0.25, 1 and 2 GiB) into a scratch
directory, then in a fresh process each reads:

- ``read_window``: the 25 ms window one second into the recording (stops reading after it);
- ``read_last_window``: the last 25 ms (reads the whole file through a rolling buffer);
- ``read_events``: the whole recording (the smallest file only: the contrast).

and reports the child's peak RSS (``VmHWM``) and wall time. The files are deleted
afterwards.

    .venv/bin/python benchmarks/bench_windows.py [--sizes-gib 0.25,1,2] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RATE = 20_000_000  # events per second of recording (a busy HD sensor)
W, H = 1280, 720

CHILD = r"""
import sys, time
from evpr.events.readers import read_events, read_last_window, read_window
mode, path = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
if mode == "window":
    ev = read_window(path, 1_000_000 - 25_000, 1_000_000)
elif mode == "last":
    ev, _ = read_last_window(path, 25_000)
else:
    ev, _ = read_events(path)
dt = time.perf_counter() - t0
# VmHWM: this process's peak RSS (ru_maxrss would carry the parent's peak over the exec)
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
print(len(ev), hwm, dt)
"""


def write_raw(path: Path, gib: float) -> int:
    """An EVT 2.0 file of about ``gib`` GiB at :data:`RATE` events/s; returns its events."""
    from evpr.events.readers.evt2 import encode_evt2_words
    from evpr.events.types import make_events

    target = int(gib * 2**30)
    rng = np.random.default_rng(0)
    written, n_events, t_next = 0, 0, 0
    with path.open("wb") as f:
        f.write(f"% evt 2.0\n% format EVT2;width={W};height={H}\n% end\n".encode())
        while written < target:
            n = 10_000_000
            t = t_next + np.sort(rng.integers(0, n * 1_000_000 // RATE, n))
            t_next = int(t[-1]) + 1
            ev = make_events(rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n))
            words, t0 = encode_evt2_words(ev)
            assert t0 == 0, "the recording must stay in one 2**34 us epoch"
            f.write(words.tobytes())
            written += words.nbytes
            n_events += n
    return n_events


def child(mode: str, path: Path) -> tuple[int, float, float]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, mode, str(path)],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    n, rss_kib, dt = out.stdout.split()
    return int(n), int(rss_kib) / 1024, float(dt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes-gib", default="0.25,1,2")
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()))
    args = ap.parse_args(argv)
    sizes = [float(s) for s in args.sizes_gib.split(",")]
    print(f"{os.cpu_count()} CPUs; EVT 2.0 at {RATE / 1e6:g} M events/s, {W}x{H}")
    print("\n| file | events | read | events read | peak RSS | time |")
    print("|---:|---:|---|---:|---:|---:|")
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="bench-windows-") as tmp:
        for k, gib in enumerate(sizes):
            path = Path(tmp) / f"rec_{gib:g}.raw"
            t0 = time.perf_counter()
            n = write_raw(path, gib)
            size = path.stat().st_size / 2**30
            print(f"<!-- wrote {size:.2f} GiB in {time.perf_counter() - t0:.0f} s -->")
            modes = ["window", "last"] + (["whole"] if k == 0 else [])
            for mode in modes:
                m, rss, dt = child(mode, path)
                name = {
                    "window": "read_window (1 s in)",
                    "last": "read_last_window",
                    "whole": "read_events (whole)",
                }[mode]
                print(
                    f"| {size:.2f} GiB | {n / 1e6:.0f} M | {name} | {m:,} | {rss:,.0f} MiB | {dt:.1f} s |"
                )
            path.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
