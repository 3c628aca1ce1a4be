"""The localisation service over HTTP on loopback vs the same pipeline in-process.

For each concurrency level (default 1, 2, 4, 8) a bounded loop of ``--requests`` requests is
sent by that many client threads (one ``evpr.client.Localizer`` each) to a real ``evpr serve``
on 127.0.0.1; the table gives client-side latency p50/p95/p99, throughput, errors, and the
server's per-stage means (queue, decode, frame, embed, search, rerank, server total). The
baseline, in the same run and process, calls ``service.pipeline.localize`` directly on the same
windows with the same models and index.

Goals (issue 6): everything but the event branch's inference ("embed") under 10 % of the
request time (measured at concurrency 1, where no request waits for another; the client-side
latency is the request time), and no errors at concurrency 8.

    .venv/bin/python benchmarks/bench_service.py [--models MODEL_DIR --index INDEX_DIR]
        [--dataset DATASET] [--requests 40] [--concurrency 1,2,4,8] [--workers 2]
        [--processes 1,2]

Without ``--models/--index`` a randomly initialised ``--preset`` (default lite) network is
exported and a ``--db-size`` image index built in a scratch directory (weights do not change the
speed; needs the train extra). Query windows come from the daytime test samples of
``--dataset`` or, without it, are synthetic moving edges on the model's event grid.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = ("queue", "decode", "frame", "embed", "search", "rerank")


def _scratch_artifacts(preset: str, db_size: int, scratch: Path) -> tuple[Path, Path]:
    import cv2

    from evpr.learning.model import CrossModalNet, get_preset
    from evpr.learning.model.checkpoint import save_checkpoint
    from index_builder.build import main as build_index
    from model_export.export import main as export_main

    ckpt = save_checkpoint(scratch / "random.pt", CrossModalNet(get_preset(preset)))
    models = export_main(checkpoint=ckpt, out=scratch / "models")
    rng = np.random.default_rng(0)
    (scratch / "imgs").mkdir()
    rows = ["path,lat,lon,id"]
    for i in range(db_size):
        img = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (320, 240))
        cv2.imwrite(str(scratch / "imgs" / f"{i:05d}.jpg"), img)
        rows.append(f"imgs/{i:05d}.jpg,{-27.47 + i * 1e-4:.6f},153.02,img{i}")
    (scratch / "db.csv").write_text("\n".join(rows) + "\n")
    index = build_index(images_csv=scratch / "db.csv", models=models, out=scratch / "index")
    return models, index


def _synthetic_windows(width: int, height: int, n: int, seed: int = 0) -> list:
    """Moving bars and boxes: ~20k events in 25 ms, the density of a DAVIS346 street scene."""
    from evpr.events.types import EventStream, make_events

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        xs, ys = [], []
        for _ in range(12):
            x0, y0 = rng.integers(0, width - 40), rng.integers(0, height - 40)
            w, h = rng.integers(10, 40, 2)
            xs += [np.arange(x0, x0 + w), np.full(h, x0), np.arange(x0, x0 + w), np.full(h, x0 + w)]
            ys += [np.full(w, y0), np.arange(y0, y0 + h), np.full(w, y0 + h), np.arange(y0, y0 + h)]
        px, py = np.concatenate(xs), np.concatenate(ys)
        sel = rng.integers(0, len(px), 20_000)
        t = np.sort(rng.integers(0, 25_000, len(sel))) + i * 100_000
        jitter = rng.integers(-1, 2, (2, len(sel)))
        x = np.clip(px[sel] + jitter[0], 0, width - 1)
        y = np.clip(py[sel] + jitter[1], 0, height - 1)
        out.append(EventStream(make_events(x, y, t, rng.integers(0, 2, len(sel))), width, height))
    return out


def _dataset_windows(dataset: Path, n: int) -> list:
    from evpr.datasets.format import Dataset

    ds = Dataset.open(dataset)
    arch = ds.events("daytime")
    wins = [arch.event_window(s.t_us, 25_000) for s in ds.samples("daytime", split="test")]
    wins = [w for w in wins if len(w) >= 50]
    return (wins * (n // max(len(wins), 1) + 1))[:n]


def add_artifact_args(ap: argparse.ArgumentParser) -> None:
    """The options :func:`load_or_build` reads: trained artifacts, or a random network."""
    ap.add_argument("--models", type=Path)
    ap.add_argument("--index", type=Path)
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--db-size", type=int, default=500)


def load_or_build(args: argparse.Namespace, prefix: str):
    """(models dir, index dir, loaded resources, query windows, their source, scratch dir or
    None): ``args.models``/``args.index`` when given, else a random ``args.preset`` network and
    an ``args.db_size``-image index built in a scratch directory (the caller cleans it up)."""
    from service.resources import load_resources

    scratch = None
    if args.models and args.index:
        models, index = args.models, args.index
    else:
        scratch = tempfile.TemporaryDirectory(prefix=prefix)
        print(f"building a random {args.preset} model and a {args.db_size}-image index ...")
        models, index = _scratch_artifacts(args.preset, args.db_size, Path(scratch.name))
    res = load_resources(models, index, ort_threads=args.ort_threads)
    if args.dataset:
        windows = _dataset_windows(args.dataset, 64)
        source = f"daytime test windows of {args.dataset}"
    else:
        windows = _synthetic_windows(*res.frame_grid, 16)
        source = f"synthetic 20k-event windows on the {res.frame_grid[0]}x{res.frame_grid[1]} grid"
    return models, index, res, windows, source, scratch


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def in_process(res, windows: list, top_k: int, reps: int) -> dict:
    """``service.pipeline.localize`` called directly: per-stage and total medians (ms)."""
    from service.app import default_rerank_depth
    from service.pipeline import localize
    from service.schemas import LocalizeOptions
    from service.settings import Settings

    opts = LocalizeOptions(rerank=True)  # the full pipeline, as the HTTP side asks for it
    depth = default_rerank_depth(Settings(), res)  # the depth the served requests re-rank
    localize(res, windows[0], opts, top_k=top_k, rerank_depth=depth)  # warm-up
    lat, stages = [], {s: [] for s in STAGES}
    for i in range(reps):
        t0 = time.perf_counter()
        out = localize(res, windows[i % len(windows)], opts, top_k=top_k, rerank_depth=depth)
        lat.append((time.perf_counter() - t0) * 1e3)
        for s in STAGES:
            stages[s].append(out["timings_ms"].get(s, 0.0))
    return {"lat": lat, "stages": stages, "errors": 0, "wall": sum(lat) / 1e3, "n": reps}


def _run_clients(loop, conc: int, lat: list, stages: dict, errors: list, n: int) -> dict:
    """Run ``loop`` in ``conc`` client threads; the row of what they recorded, with the wall time."""
    threads = [threading.Thread(target=loop) for _ in range(conc)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return {
        "lat": lat,
        "stages": stages,
        "errors": errors,
        "wall": time.perf_counter() - t0,
        "n": n,
    }


def over_http(url: str, windows: list, top_k: int, conc: int, n: int) -> dict:
    """``n`` requests from ``conc`` client threads; latency measured around ``localize``."""
    from evpr.client import Localizer

    lat, stages, errors = [], {s: [] for s in (*STAGES, "total")}, []
    lock = threading.Lock()
    counter = iter(range(n))

    def loop() -> None:
        with Localizer(url, trust_env=False) as loc:
            loc.localize(windows[0], top_k=top_k, rerank=True)  # connect + warm-up, not counted
            while True:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                t0 = time.perf_counter()
                try:
                    out = loc.localize(windows[i % len(windows)], top_k=top_k, rerank=True)
                except Exception as exc:  # noqa: BLE001 - counted and reported
                    with lock:
                        errors.append(repr(exc)[:120])
                    continue
                ms = (time.perf_counter() - t0) * 1e3
                with lock:
                    lat.append(ms)
                    for s in stages:
                        stages[s].append(out.timings_ms.get(s, 0.0))

    return _run_clients(loop, conc, lat, stages, errors, n)


def over_raw_http(url: str, windows: list, top_k: int, conc: int, n: int) -> dict:
    """The same load from a lean client: the standard library's ``http.client`` on one kept-alive
    connection per thread, bodies packed once beforehand, only ``timings_ms`` read from the
    answers. It leaves the cores to the server (``evpr.client.Localizer`` encodes each window
    and builds result objects: a few ms of the client's own CPU per request)."""
    import http.client
    import json
    from urllib.parse import urlencode, urlsplit

    parts = urlsplit(url)
    bodies = []
    for w in windows:
        q = {"width": w.width, "height": w.height, "top_k": top_k, "rerank": "true"}
        bodies.append((f"/localize?{urlencode(q)}", np.ascontiguousarray(w.events).tobytes()))
    lat, stages, errors = [], {s: [] for s in (*STAGES, "total")}, []
    lock = threading.Lock()
    counter = iter(range(n))
    headers = {"content-type": "application/octet-stream"}

    def loop() -> None:
        conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=60)
        conn.request("POST", bodies[0][0], body=bodies[0][1], headers=headers)
        conn.getresponse().read()  # connect + warm-up, not counted
        while True:
            with lock:
                i = next(counter, None)
            if i is None:
                conn.close()
                return
            path, body = bodies[i % len(bodies)]
            t0 = time.perf_counter()
            conn.request("POST", path, body=body, headers=headers)
            resp = conn.getresponse()
            data = resp.read()
            ms = (time.perf_counter() - t0) * 1e3
            if resp.status != 200:
                with lock:
                    errors.append(f"{resp.status} {data[:80]!r}")
                continue
            timings = json.loads(data)["timings_ms"]
            with lock:
                lat.append(ms)
                for s in stages:
                    stages[s].append(timings.get(s, 0.0))

    return _run_clients(loop, conc, lat, stages, errors, n)


def http_floor(url: str, window, n: int) -> dict[str, list[float]]:
    """Round trips that skip the pipeline: ``GET /healthz``, and the same event body POSTed with
    an unknown Content-Type (read, admitted, handed to a worker, refused with 415)."""
    import httpx

    body = np.ascontiguousarray(window.events).tobytes()
    params = {"width": window.width, "height": window.height}
    out: dict[str, list[float]] = {"GET /healthz": [], "POST body -> 415": []}
    with httpx.Client(base_url=url, trust_env=False) as c:
        c.get("/healthz")
        for _ in range(n):
            t0 = time.perf_counter()
            c.get("/healthz")
            out["GET /healthz"].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            r = c.post(
                "/localize", content=body, params=params, headers={"content-type": "text/x-bench"}
            )
            out["POST body -> 415"].append((time.perf_counter() - t0) * 1e3)
            assert r.status_code == 415, r.text
    return out


def _row(name: str, r: dict) -> str:
    lat, st = r["lat"], r["stages"]
    mean = {s: statistics.fmean(v) if v else float("nan") for s, v in st.items()}
    rps = len(lat) / r["wall"] if r["wall"] else float("nan")
    cells = [f"{_pct(lat, 50):7.1f}", f"{_pct(lat, 95):7.1f}", f"{_pct(lat, 99):7.1f}"]
    cells += [f"{rps:6.1f}", f"{len(r['errors']) if isinstance(r['errors'], list) else 0:4d}"]
    cells += [f"{mean[s]:6.2f}" for s in STAGES]
    cells.append(f"{mean.get('total', float('nan')):7.1f}")
    return f"| {name:<34} | {len(lat):4d} | " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_artifact_args(ap)
    ap.add_argument("--requests", type=int, default=40, help="requests per concurrency level")
    ap.add_argument("--concurrency", default="1,2,4,8")
    ap.add_argument(
        "--workers", type=int, default=None, help="evpr serve --workers (default: the server's)"
    )
    ap.add_argument("--max-queue", type=int, default=16)
    ap.add_argument("--ort-threads", type=int, default=None)
    ap.add_argument("--top-k", type=int, default=10)
    ap.add_argument(
        "--runtimes",
        default="auto",
        help="comma-separated servers to measure, one row set each: auto or BACKEND/PRECISION "
        "(e.g. auto,onnxruntime/fp32,openvino/int8); runtimes on other graphs than the index's "
        "are skipped",
    )
    ap.add_argument(
        "--client",
        choices=("localizer", "raw"),
        default="localizer",
        help="localizer: evpr.client.Localizer, as users call it; raw: a lean http.client load "
        "generator that leaves the cores to the server",
    )
    ap.add_argument(
        "--processes",
        default="1",
        help="comma-separated evpr serve --processes values, one row set each (e.g. 1,2); the "
        "last concurrency level's req/s is compared between them",
    )
    args = ap.parse_args(argv)

    from service.runner import start_server

    models, index, res, windows, source, scratch = load_or_build(args, "bench-service-")
    levels = [int(c) for c in args.concurrency.split(",")]
    print(
        f"models {models} ({res.models.identity.get('preset')}, in-process {res.models.runtime.key}), "
        f"index {index} ({len(res.index)} images, {res.index.factory}); {source}; "
        f"{os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f}), "
        f"evpr serve --workers {args.workers or 'default'}, threads {args.ort_threads or 'default'}"
    )

    rows = [("in-process", in_process(res, windows, args.top_k, args.requests))]
    extra = ["--max-queue", str(args.max_queue)]
    if args.workers:
        extra += ["--workers", str(args.workers)]
    if args.ort_threads:
        extra += ["--ort-threads", str(args.ort_threads)]
    floor: dict[str, list[float]] = {}
    firsts = []  # (runtime label, its c=1 row)
    by_processes: dict[int, dict] = {}  # processes -> the last level's row (first runtime)
    runs = [(spec.strip(), int(p)) for p in args.processes.split(",") for spec in args.runtimes.split(",")]  # fmt: skip
    for spec, procs in runs:
        label = spec
        backend, precision = ([*label.split("/"), "auto"] if label != "auto" else [label] * 2)[:2]
        graphs = "int8" if precision == "int8" else "fp32"
        if precision != "auto" and res.index.graphs and graphs != res.index.graphs:
            print(f"skipping {label}: the index was embedded with the {res.index.graphs} graphs")
            continue
        run_args = [*extra, "--backend", backend, "--precision", precision]
        run_args += ["--processes", str(procs)]
        with start_server(index, models, extra_args=run_args, timeout_s=300) as server:
            info = httpx.get(server.url + "/info", trust_env=False).json()["model"]
            label = (
                f"{label} -> {info['backend']}/{info['precision']}" if label == "auto" else label
            )
            if procs > 1:
                label = f"{procs} proc {label}"
            if not floor:
                floor = http_floor(server.url, windows[0], args.requests)
            send = over_raw_http if args.client == "raw" else over_http
            for c in levels:
                r = send(server.url, windows, args.top_k, c, args.requests)
                rows.append((f"{label} c={c}", r))
                if c == 1:
                    firsts.append((label, r))
            by_processes.setdefault(procs, r)

    head = "| run                                |    n |  p50 ms |  p95 ms |  p99 ms |  req/s |  err | "
    head += " | ".join(f"{s:>6}" for s in STAGES) + " | srv tot |"
    print("\n" + head)
    print("|" + "|".join("-" * (len(c) + 0) for c in head.split("|")[1:-1]) + "|")
    for name, r in rows:
        print(_row(name, r))
    print("(stage columns: server-side means in ms; latency: client-side, around localize())")
    n_ev = len(windows[0])
    for name, lat in floor.items():
        print(
            f"HTTP floor, {name} ({n_ev} events = {n_ev * 13 / 1024:.0f} KiB for the POST): "
            f"p50 {_pct(lat, 50):.1f} ms, p95 {_pct(lat, 95):.1f} ms"
        )

    base = rows[0][1]
    for label, one in firsts:
        if not one["lat"]:
            continue
        embed = statistics.median(one["stages"]["embed"])
        total = statistics.median(one["lat"])
        share = 1.0 - embed / total
        rerank = statistics.median(one["stages"]["rerank"])
        print(
            f"\n{label}: non-embed share of the request time at c=1: {share:.1%} (median embed "
            f"{embed:.1f} ms, rerank {rerank:.1f} ms, of {total:.1f} ms; in-process pipeline "
            f"{statistics.median(base['lat']):.1f} ms) -> {'PASS' if share < 0.10 else 'FAIL'} (< 10 %)"
        )
    if len(by_processes) > 1:
        base_p = min(by_processes)
        rps = {p: len(r["lat"]) / r["wall"] for p, r in by_processes.items()}
        for p in sorted(by_processes):
            if p != base_p:
                ratio = rps[p] / rps[base_p]
                print(
                    f"{p} processes vs {base_p} at c={levels[-1]}: {rps[p]:.1f} vs "
                    f"{rps[base_p]:.1f} req/s = {ratio:.2f}x -> {'PASS' if ratio >= 1.6 else 'FAIL'}"
                    " (>= 1.6x)"
                )
    last = rows[-1]
    errs = last[1]["errors"]
    print(
        f"errors at {last[0]}: {len(errs)} -> {'PASS' if not errs else 'FAIL'}"
        + (f" ({errs[:3]})" if errs else "")
    )
    if scratch:
        scratch.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
