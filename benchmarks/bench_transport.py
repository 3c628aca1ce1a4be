"""What the HTTP client costs in a ``POST /localize`` round trip over loopback: ``httpx`` (the
transport of ``evpr.client.Localizer``) against the standard library's ``http.client``, the same
packed bodies, requests alternating in one run, each on one kept-alive connection.

Two kinds of request per body: a real one (retrieval only, ``top_k=10``: the whole server
pipeline) and one with an unknown content type, which the server answers 415 without decoding:
the floor of sending that many bytes and reading an answer.

The bodies: the 25 ms event windows of the first ``--queries`` test samples of ``--traverse``
in ``--dataset``, packed as ``evpr.client`` packs them.

    .venv/bin/python benchmarks/bench_transport.py [--demo demo] [--traverse night]
        [--queries 40] [--repeats 3]

``--demo`` is a ``make demo`` directory (``data/``, ``models/``, ``index/``).
"""

from __future__ import annotations

import argparse
import http.client
import statistics
import sys
import time
from pathlib import Path
from urllib.parse import urlencode, urlparse

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _bodies(data: Path, traverse: str, n: int) -> list[tuple[bytes, dict]]:
    from evpr.client.localizer import _request_parts
    from evpr.datasets.format import Dataset

    ds = Dataset.open(data)
    archive = ds.events(traverse)
    samples = sorted(ds.samples(traverse, "test"), key=lambda s: s.t_us)[:n]
    out = []
    for s in samples:
        window = archive.event_window(s.t_us, 25_000)
        options = {"top_k": 10, "rerank": False, "t_end_us": s.t_us}
        out.append(_request_parts(window, ds.sensor, options))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("demo"))
    ap.add_argument("--traverse", default="night")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import httpx

    from service.runner import start_server

    bodies = _bodies(args.demo / "data", args.traverse, args.queries)
    kib = statistics.median(len(b) for b, _ in bodies) / 1024
    server = start_server(args.demo / "index", args.demo / "models")
    try:
        url = urlparse(server.url)
        hx = httpx.Client()
        hc = http.client.HTTPConnection(url.hostname, url.port)

        def with_httpx(body: bytes, params: dict, ctype: str) -> tuple[float, int]:
            t = time.perf_counter()
            r = hx.post(
                server.url + "/localize",
                content=body,
                params=params,
                headers={"content-type": ctype},
            )
            r.read()
            return (time.perf_counter() - t) * 1e3, r.status_code

        def with_stdlib(body: bytes, params: dict, ctype: str) -> tuple[float, int]:
            q = urlencode(
                {k: str(v).lower() if isinstance(v, bool) else v for k, v in params.items()}
            )
            t = time.perf_counter()
            hc.request("POST", "/localize?" + q, body=body, headers={"content-type": ctype})
            r = hc.getresponse()
            r.read()
            return (time.perf_counter() - t) * 1e3, r.status

        clients = {"httpx (evpr.client)": with_httpx, "http.client": with_stdlib}
        kinds = {"localize (200)": ("application/octet-stream", 200),
                 "unknown type (415)": ("application/x-unknown", 415)}  # fmt: skip
        ms: dict[tuple[str, str], list[float]] = {(c, k): [] for c in clients for k in kinds}
        for _ in range(args.repeats):
            for body, params in bodies:
                for kind, (ctype, status) in kinds.items():
                    for name, send in clients.items():
                        took, got = send(body, params, ctype)
                        if got != status:
                            raise SystemExit(f"{name} {kind}: HTTP {got}, expected {status}")
                        ms[(name, kind)].append(took)
        hx.close()
        hc.close()
    finally:
        server.stop()

    print(f"{len(bodies)} bodies of {kib:.0f} KiB (median), x{args.repeats}, loopback\n")
    print("| client | request | p50 ms | p90 ms |")
    print("|---|---|---:|---:|")
    for (name, kind), v in ms.items():
        v = sorted(v)
        print(f"| {name} | {kind} | {statistics.median(v):.2f} | {v[int(0.9 * len(v))]:.2f} |")


if __name__ == "__main__":
    main()
