"""The demo's ``map_scale`` block: the same test queries over HTTP against the whole route.

The paper's protocol (and the demo's main table) puts only the test stretch of the daytime
traverse in the database (100 images, 1 km on the demo route). A robot's map is the whole
route: this step builds a second index of every daytime image (all splits, ``evpr index build
--split all``), serves it with the same models and replays the same test-split queries:
retrieval, hybrid and sequence matching (docs/results.md, "Map scale").
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("evpr.demo")

#: The sequence length of the map-scale replay (issue 33's table: sequence 10).
MAP_SCALE_SEQUENCE = 10


def replay_map_scale(
    data: Path, models: Path, out: Path, rerank_default: bool, sequence: int = MAP_SCALE_SEQUENCE
) -> dict:
    """Index every daytime image into ``out`` (kept when it exists), serve it, replay the
    test-split queries; returns the ``map_scale`` block (``database_size``, ``retrieval``,
    ``hybrid``, ``sequence``: :func:`evpr.demo.replay` reports)."""
    from evpr.demo_replay import replay
    from index_builder.build import main as build_main
    from service.runner import start_server

    if not (out / "manifest.json").is_file():
        build_main(
            dataset=data, traverse="daytime", split="all", images="rgb", models=models,
            out=out, overwrite=True,
        )  # fmt: skip
    server = start_server(out, models)
    try:
        log.info("[map scale] %s: the test queries against every daytime image", server.url)
        seq = replay(data, server.url, rerank=rerank_default, sequence=sequence)
        block = {
            "database": "every daytime image (all splits)",
            "database_size": index_size(out),
            "retrieval": replay(data, server.url, rerank=False),
            "hybrid": replay(data, server.url, rerank=True),
            "sequence": seq,
        }
    finally:
        server.stop()
    return block


def index_size(index: Path) -> int:
    """The number of images in an index (its manifest's ``count``)."""
    import json

    return int(json.loads((index / "manifest.json").read_text())["count"])


def _mean_r1(rep: dict) -> float:
    return float(np.mean([t["recall@1"] for t in rep["traverses"].values()]))


def summary(report: dict) -> dict:
    """Mean Recall@1 of each replay against the test stretch and against the whole route."""
    block = report["map_scale"]
    out = {}
    for name in ("retrieval", "hybrid"):
        out[name] = {"stretch": _mean_r1(report[name]), "route": _mean_r1(block[name])}
    out["sequence"] = {"route": _mean_r1(block["sequence"]), "length": block["sequence"]["length"]}
    return out


def format_map_scale(report: dict) -> str:
    """One line a replay: mean Recall@1 at the test stretch and at the whole route."""
    block = report.get("map_scale")
    if not block:
        return ""
    s = summary(report)
    stretch = block.get("stretch_size")
    size = f"{stretch} -> " if stretch else ""
    return (
        f"map scale (the database {size}{block['database_size']} images, every daytime one): "
        f"mean Recall@1 retrieval {s['retrieval']['stretch']:.2f} -> {s['retrieval']['route']:.2f}, "
        f"hybrid {s['hybrid']['stretch']:.2f} -> {s['hybrid']['route']:.2f}, "
        f"sequence {s['sequence']['length']} {s['sequence']['route']:.2f}"
    )
