"""What each ``POST /localize`` body type costs per 100k events: bytes, client-side encoding and
server-side decoding (``service.decode.decode_body``, validation included), in one run.

The events: 100k events of a 346x260 sensor over 25 ms (a dense street scene), sorted by time.
Encoders are the ones a client would use: ``evpr.client`` packs the 13-byte records
(octet-stream), ``numpy.save`` writes ``.npy``, ``json.dumps`` the column lists, and
``evpr.events.readers.evt2/evt3`` the Prophesee RAW words. Medians of ``--runs``.

    .venv/bin/python benchmarks/bench_bodies.py [--events 100000] [--runs 15]
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

W, H = 346, 260


def _events(n: int):
    from evpr.events.types import make_events

    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 25_000, n))
    return make_events(rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n))


def _encoders(ev: np.ndarray) -> dict:
    from evpr.events.readers.evt2 import encode_evt2
    from evpr.events.readers.evt3 import encode_evt3

    def packed() -> bytes:
        return np.ascontiguousarray(ev).tobytes()

    def npy() -> bytes:
        buf = io.BytesIO()
        np.save(buf, ev, allow_pickle=False)
        return buf.getvalue()

    def as_json() -> bytes:
        cols = {k: ev[k].tolist() for k in ("x", "y", "t", "p")}
        return json.dumps({"sensor": {"width": W, "height": H}, "events": cols}).encode()

    return {
        "application/octet-stream": packed,
        "application/x-npy": npy,
        "application/json": as_json,
        "application/x-evt3": lambda: encode_evt3(ev, W, H),
        "application/x-evt2": lambda: encode_evt2(ev, W, H),
    }


def _median_ms(fn, runs: int) -> float:
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--events", type=int, default=100_000)
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()

    from service.decode import decode_body

    ev = _events(args.events)
    scale = 100_000 / args.events
    print(f"{args.events} events, {W}x{H}; per 100k events:\n")
    print("| body | bytes | encode ms | decode ms | decode vs octet-stream |")
    print("|---|---:|---:|---:|---:|")
    base = None
    for kind, enc in _encoders(ev).items():
        body = enc()
        stream, _ = decode_body(kind, body, W, H, None)
        assert len(stream) == len(ev), (kind, len(stream))
        enc_ms = _median_ms(enc, args.runs) * scale
        dec_ms = _median_ms(lambda k=kind, b=body: decode_body(k, b, W, H, None), args.runs) * scale
        base = base or dec_ms
        print(
            f"| `{kind}` | {len(body) * scale / 1e6:.2f} MB | {enc_ms:.2f} | {dec_ms:.2f} | "
            f"{dec_ms / base:.1f}x |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
