"""Recall@1 and latency as the database grows: the test stretch, the whole route, a city.

The same queries at every size, the demo route's test split of every traverse, replayed over
HTTP against the demo's models (``evpr.demo.replay.replay``): retrieval, hybrid (the service's
default re-ranking) and sequence matching over ``--sequence`` queries. The databases:

- ``stretch``: the demo's index (the daytime test stretch: the paper's protocol);
- ``route``: every daytime image of the demo route (all splits);
- ``city-N``: the route plus the daytime images of a long simulated route of another seed
  (``evpr simulate --places P --traverses daytime --seed 7``), moved 1 degree north so that
  none lies within the radius of a query: look-alike streets the queries must beat, N images
  in all.

    .venv/bin/python benchmarks/bench_map_scale.py --demo demo [--city CITY_DATASET]
        [--sizes 1000,2004] [--sequence 10] [--out bench-map-scale]

Without ``--city`` the long route is simulated into ``OUT/city`` (``--city-places`` places;
minutes on 2 cores). Recall comes from one replay per database; the latency from a second
pass with every server up at once, each query window sent to each database in turn (the
machine's load then drifts alike for all of them). Prints a table, writes
``OUT/map_scale.json`` and ``OUT/map_scale.png``.
Goal (issue 33): the 2,000-place query latency within 1.5x of the test stretch's.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: How far north the city's images are moved (degrees latitude, ~111 km).
CITY_SHIFT_DEG = 1.0


def _route_rows(dataset: Path, route: str, shift_deg: float = 0.0) -> list[dict]:
    """Index CSV rows of a dataset's daytime RGB images, in route order."""
    from evpr.datasets.format import Dataset

    ds = Dataset.open(dataset)
    return [
        {
            "path": str(s.rgb),
            "lat": f"{s.lat + shift_deg:.8f}",
            "lon": f"{s.lon:.8f}",
            "id": f"{route}-{s.index}",
            "route": route,
            "position": s.index,
        }
        for s in ds.samples("daytime")
    ]


def _write_csv(rows: list[dict], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def _index(csv_path: Path, models: Path, out: Path) -> Path:
    from index_builder.build import main as build_main

    if not (out / "manifest.json").is_file():
        build_main(dataset=None, images_csv=csv_path, models=models, out=out, overwrite=True)
    return out


def _measure(name: str, index: Path, models: Path, data: Path, sequence: int) -> dict:
    """Replay the demo's test queries against one index; mean Recall@1 and latency."""
    from evpr.demo.map_scale import index_size
    from evpr.demo.replay import mean_over_traverses, replay
    from service.runner import start_server

    server = start_server(index, models)
    try:
        retr = replay(data, server.url, rerank=False)
        hyb = replay(data, server.url, rerank=True)
        seq = replay(data, server.url, rerank=True, sequence=sequence)
    finally:
        server.stop()
    row = {"database": name, "images": index_size(index)}
    for label, rep in (("retrieval", retr), ("hybrid", hyb), (f"sequence_{sequence}", seq)):
        row[f"{label}_r1"] = mean_over_traverses(rep)
        row[f"{label}_p50_ms"] = rep["latency_ms_p50"]
        row[f"{label}_server_p50_ms"] = mean_over_traverses(rep, "server_ms_p50")
    print(f"{name}: {json.dumps(row)}", flush=True)
    return row


def _interleaved_latency(indexes: dict[str, Path], models: Path, data: Path, n: int) -> dict:
    """Median server-side and HTTP time (ms) of a re-ranked request per index, every server
    up at once and each query window sent to each in turn (the machine's load drifts alike
    for all of them)."""
    from contextlib import ExitStack

    from evpr.client import Localizer
    from evpr.datasets.format import Dataset
    from service.runner import start_server

    ds = Dataset.open(data)
    windows = []
    for trav in ds.traverses:
        arch = ds.events(trav)
        windows += [(arch, s) for s in ds.samples(trav, split="test")]
    step = max(1, len(windows) // n)
    windows = windows[::step][:n]
    http: dict[str, list[float]] = {k: [] for k in indexes}
    server: dict[str, list[float]] = {k: [] for k in indexes}
    with ExitStack() as stack:
        clients = {
            k: stack.enter_context(Localizer(stack.enter_context(start_server(i, models)).url))
            for k, i in indexes.items()
        }
        for arch, s in windows:
            win = arch.event_window(s.t_us, 25_000)
            for k, c in clients.items():
                t0 = time.perf_counter()
                res = c.localize(win, top_k=10, t_end_us=s.t_us, rerank=True)
                http[k].append((time.perf_counter() - t0) * 1e3)
                server[k].append(res.timings_ms["total"])
    return {
        k: {"http_p50_ms": float(np.median(http[k])), "server_p50_ms": float(np.median(server[k]))}
        for k in indexes
    }


def _previous_rows(path: Path) -> dict[str, dict]:
    """The recall rows of an earlier run, by database name ({} without one)."""
    if not path.is_file():
        return {}
    return {r["database"]: r for r in json.loads(path.read_text())}


def _city(args, out: Path) -> Path:
    if args.city:
        return args.city
    from evpr.datasets.simulate import simulate

    city = out / "city"
    if not (city / "dataset.json").is_file():
        simulate(city, preset="demo", places=args.city_places, traverses=["daytime"], seed=7,
                 overwrite=True)  # fmt: skip
    return city


def _table(rows: list[dict], sequence: int) -> str:
    base = rows[0]
    lines = [
        f"| database | images | retrieval R@1 | hybrid R@1 | sequence {sequence} R@1 | "
        "hybrid p50 ms (HTTP) | server p50 ms | x stretch |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        ratio = r["server_p50_ms"] / base["server_p50_ms"]
        lines.append(
            f"| {r['database']} | {r['images']} | {r['retrieval_r1']:.3f} | {r['hybrid_r1']:.3f} "
            f"| {r[f'sequence_{sequence}_r1']:.3f} | {r['http_p50_ms']:.1f} | "
            f"{r['server_p50_ms']:.1f} | {ratio:.2f} |"
        )
    return "\n".join(lines)


def _plot(rows: list[dict], sequence: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["images"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (
        ("retrieval_r1", "retrieval"),
        ("hybrid_r1", "hybrid"),
        (f"sequence_{sequence}_r1", f"sequence {sequence}"),
    ):
        ax.plot(x, [r[key] for r in rows], marker="o", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("database images")
    ax.set_ylabel("mean Recall@1 (test queries)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("demo"), help="a `make demo` output")
    ap.add_argument("--city", type=Path, help="a long simulated daytime route (dataset dir)")
    ap.add_argument("--city-places", type=int, default=1800)
    ap.add_argument("--sizes", default="1000,2004", help="city database sizes (images)")
    ap.add_argument("--sequence", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("bench-map-scale"))
    ap.add_argument("--latency-queries", type=int, default=120, help="per database")
    ap.add_argument(
        "--reuse-recall",
        action="store_true",
        help="take each database's recall from OUT/map_scale.json when it has it (latency only)",
    )
    args = ap.parse_args(argv)
    data, models = args.demo / "data", args.demo / "models"
    out = args.out
    route = _route_rows(data, "demo")
    indexes = {"stretch": args.demo / "index"}
    indexes["route"] = _index(_write_csv(route, out / "route.csv"), models, out / "index-route")
    city = _route_rows(_city(args, out), "city", CITY_SHIFT_DEG)
    for size in (int(s) for s in args.sizes.split(",")):
        extra = city[: max(0, size - len(route))]
        if len(route) + len(extra) < size:
            print(f"city-{size}: the city route has only {len(city)} images; skipped")
            continue
        name = f"city-{size}"
        csv_path = _write_csv(route + extra, out / f"{name}.csv")
        indexes[name] = _index(csv_path, models, out / f"index-{name}")
    old = _previous_rows(out / "map_scale.json") if args.reuse_recall else {}
    rows = [old.get(k) or _measure(k, i, models, data, args.sequence) for k, i in indexes.items()]
    latency = _interleaved_latency(indexes, models, data, args.latency_queries)
    for r in rows:
        r.update(latency[r["database"]])
    (out / "map_scale.json").write_text(json.dumps(rows, indent=2))
    _plot(rows, args.sequence, out / "map_scale.png")
    print(_table(rows, args.sequence))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
