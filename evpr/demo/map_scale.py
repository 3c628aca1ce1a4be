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

log = logging.getLogger("evpr.demo")

#: The sequence length of the map-scale replay (issue 33's table: sequence 10).
MAP_SCALE_SEQUENCE = 10


def replay_map_scale(
    data: Path,
    models: Path,
    out: Path,
    rerank_default: bool,
    sequence: int = MAP_SCALE_SEQUENCE,
    *,
    stretch_index: Path | None = None,
    overwrite: bool = False,
) -> dict:
    """Index every daytime image into ``out`` (kept when it exists, unless ``overwrite``),
    serve it, replay the test-split queries; returns the ``map_scale`` block
    (``database_size``, ``retrieval``, ``hybrid``, ``sequence``: :func:`evpr.demo.replay.replay`
    reports; ``stretch_size``: the images of ``stretch_index``, the paper's database)."""
    from evpr.demo.replay import replay
    from index_builder.build import main as build_main
    from service.runner import start_server

    if overwrite or not (out / "manifest.json").is_file():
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
    if stretch_index is not None:
        block["stretch_size"] = index_size(stretch_index)
    return block


def index_size(index: Path) -> int:
    """The number of images in an index (its manifest's ``count``)."""
    from evpr.runtime.index_store import read_manifest

    return int(read_manifest(index)["count"])


def format_map_scale(report: dict) -> str:
    """One line: each replay's mean Recall@1 at the test stretch and at the whole route."""
    block = report.get("map_scale")
    if not block:
        return ""
    from evpr.demo.replay import mean_over_traverses as mean

    stretch = block.get("stretch_size")
    size = f"{stretch} -> " if stretch else ""
    return (
        f"map scale (the database {size}{block['database_size']} images, every daytime one): "
        f"mean Recall@1 retrieval {mean(report['retrieval']):.2f} -> "
        f"{mean(block['retrieval']):.2f}, "
        f"hybrid {mean(report['hybrid']):.2f} -> {mean(block['hybrid']):.2f}, "
        f"sequence {block['sequence']['length']} {mean(block['sequence']):.2f}"
    )
