"""``make demo``: the main job end to end on the embedded default, the synthetic route.

1. generate the demo route (``evpr simulate --preset demo``);
2. train the ``lite`` network on its train split (bounded by ``--train-minutes``), starting
   from the shipped pretrained weights at a fine-tuning rate (``--init``: ``pretrained``, a
   checkpoint, or ``none`` for random weights; :mod:`evpr.learning.model.init_weights`);
3. export the branches to ONNX (parity-checked; int8 when its Recall@1 change is < 0.01);
4. build the index of the daytime test-split RGB images (and, for the map-scale replay, a
   second one of every daytime image);
5. start ``evpr serve`` on 127.0.0.1, replay the held-out (test-split) event queries of every
   traverse over HTTP with :class:`evpr.client.Localizer` (retrieval order, hybrid re-ranking,
   and sequence matching over 5 queries in one session per traverse), print Recall@1/5/10 per
   scenario and the latency p50/p95; replay the same queries against the whole-route index
   (``map_scale``: :mod:`evpr.demo.map_scale`), write ``report.json``; then stop the server
   (``--keep-serving`` leaves it up).

Every stage skips work already done (delete ``demo/`` or pass ``--overwrite`` to redo it).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from evpr.core.errors import EvprError
from evpr.datasets.format import Dataset
from evpr.demo.replay import RADIUS_M, RECALL_N, mean_over_traverses, replay

__all__ = ["RADIUS_M", "RECALL_N", "chance_r1", "cli", "format_report", "main", "replay"]

log = logging.getLogger("evpr.demo")


def _stage(name: str, done: Path, overwrite: bool) -> bool:
    """True if the stage must run; logs a skip otherwise."""
    if done.exists() and not overwrite:
        log.info("[%s] %s exists, skipping (--overwrite to redo)", name, done)
        return False
    log.info("[%s] running", name)
    return True


def _check_route_seed(dataset_json: Path, seed: int, overwrite: bool) -> None:
    """Refuse to reuse a generated route of another seed (every later stage would be skipped
    on the wrong route)."""
    if overwrite or not dataset_json.is_file():
        return
    try:
        have = json.loads(dataset_json.read_text())["provenance"]["seed"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # not a simulated route: the stage check reports what is there
    if int(have) != int(seed):
        raise EvprError(
            f"{dataset_json.parent} holds the route of seed {have}, not {seed}: "
            "use another --out or --overwrite"
        )


def chance_r1(dataset: Path) -> float:
    """Recall@1 of a blind guess: the mean fraction of the daytime test images within the
    radius of a test query (every traverse)."""
    from evpr.datasets.info import chance_by_split

    c = chance_by_split(Dataset.open(dataset), "daytime", RADIUS_M)[1].get("test")
    return float("nan") if c is None else c


def format_report(report: dict) -> str:
    """Per traverse: Recall@N of retrieval (``report["retrieval"]``) and of the hybrid
    re-ranking (``report["hybrid"]``), the latency of the hybrid requests, and which of the two
    the service returns by default (``report["default_rerank"]``, from ``/info``)."""
    ret, hyb, seq = report["retrieval"], report["hybrid"], report.get("sequence")
    cols = [f"R@{n}" for n in RECALL_N]
    depth = report.get("rerank_depth")
    w = report.get("rerank_distance_weight") or 0.0
    e = report.get("rerank_edge_weight") or 0.0
    fused = f"(distance + {e:g} x edge cost)" if e else "distance"
    how = f"the top {depth}" + (f" by logit - {w:g} x {fused}" if w else " by logit")
    groups = [("retrieval", ret), ("hybrid", hyb)]
    if seq:
        groups.append((f"sequence {seq.get('length')}", seq))
    head = " | ".join(f"{name} {' | '.join(cols)}" for name, _ in groups)
    cal = (report.get("calibration") or {}).get("methods", {}).get("hybrid") or {}
    p99 = cal.get("per_traverse_recall_at_p99")
    lines = [
        f"| traverse | queries | {head} |" + (" hybrid R@P99 |" if p99 else "")
        + " p50 ms | p95 ms |",
        "|---|---:|" + "---:|" * (len(groups) * len(cols) + bool(p99)) + "---:|---:|",
    ]  # fmt: skip
    for trav, h in hyb["traverses"].items():
        cells = " | ".join(
            f"{rep['traverses'][trav][f'recall@{n}']:.2f}" for _, rep in groups for n in RECALL_N
        )
        if p99:
            cells += f" | {p99.get(trav, float('nan')):.2f}"
        lines.append(
            f"| {trav} | {h['queries']} | {cells} | {h['latency_ms_p50'] or float('nan'):.1f} "
            f"| {h['latency_ms_p95'] or float('nan'):.1f} |"
        )
    mean = {name: mean_over_traverses(rep) for name, rep in groups}
    seq_txt = ""
    if seq:
        name = groups[-1][0]
        seq_txt = (
            f"; {name} (one session per traverse, {seq.get('method', 'auto')}, "
            f"{seq.get('costs', 'distance')} costs) "
            f"{mean[name]:.2f}, p50 {seq['latency_ms_p50']:.1f} ms"
        )
    lines.append(
        f"\nmean Recall@1: retrieval {mean['retrieval']:.2f}, hybrid {mean['hybrid']:.2f} "
        f"(re-ranking {how}){seq_txt}; chance ~{report.get('chance_r1', float('nan')):.2f}"
        f"\nhybrid queries over HTTP: latency p50 {hyb['latency_ms_p50']:.1f} ms, "
        f"p95 {hyb['latency_ms_p95']:.1f} ms; retrieval only: p50 {ret['latency_ms_p50']:.1f} ms "
        f"(a match is correct within {RADIUS_M:.0f} m)"
    )
    default = report.get("default_rerank")
    if default is not None:
        why = {
            "model.json": (
                "re-ranking beat the retrieval order on val in training"
                if default
                else "re-ranking did not beat it on val in training"
            ),
            "EVPR_DEFAULT_RERANK": "set by EVPR_DEFAULT_RERANK",
            "fallback": "the models do not say whether re-ranking helps",
        }.get(report.get("default_rerank_from"), "")
        lines.append(
            "the service's default (POST /localize without `rerank`): "
            + ("hybrid" if default else "retrieval order")
            + (f": {why}" if why else "")
        )
    if report.get("calibration"):
        from evpr.demo.calibration import format_calibration

        lines.append(format_calibration(report["calibration"]))
    if report.get("map_scale"):
        from evpr.demo.map_scale import format_map_scale

        lines.append(format_map_scale(report))
    rt = report.get("runtime")
    if rt:
        lines.append(f"inference: {rt['backend']}/{rt['precision']} ({rt['how']}; docs/runtime.md)")
    return "\n".join(lines)


def main(
    out: Path = Path("demo"),
    *,
    train_minutes: float = 6.0,
    quantize: bool = True,
    overwrite: bool = False,
    keep_serving: bool = False,
    device: str = "auto",
    sequence: int = 5,
    seed: int = 0,
    init: str | None = "pretrained",
) -> Path:
    """Run the demo into ``out``; returns the path of ``report.json``.

    ``sequence``: the length of the sequence-matching replay (the retrieval order's candidates
    of up to that many consecutive queries, one session per traverse). ``seed``: the route
    (``evpr simulate --seed``; 0 is the demo route, any other a route the defaults were never
    tuned on). ``init``: the initial weights of training (``"pretrained"``: the shipped ones,
    trained on a route of another seed; a checkpoint path; None: random weights); from an
    init, training fine-tunes at ``evpr.learning.training.train.FINETUNE_LR``.
    """
    from evpr.demo.map_scale import replay_map_scale
    from service.runner import start_server

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    data, models, index = _build(
        out, timings, train_minutes, quantize, overwrite, device, seed, init
    )
    t = time.perf_counter()
    log.info("[serve] starting evpr serve on 127.0.0.1")
    server = start_server(index, models)
    try:
        report = _replay_report(data, server.url, sequence)
        timings["replay_s"] = time.perf_counter() - t
        report["url"] = server.url
        t = time.perf_counter()
        log.info("[map scale] the same queries against every daytime image (a second server)")
        report["map_scale"] = replay_map_scale(
            data, models, out / "index-route", bool(report["default_rerank"]),
            stretch_index=index, overwrite=overwrite,
        )  # fmt: skip
        timings["map_scale_s"] = time.perf_counter() - t
        report["stage_seconds"] = timings
        path = out / "report.json"
        path.write_text(json.dumps(report, indent=2))
        print("\n" + format_report(report))
        print(f"\nreport: {path}")
        if keep_serving:
            print(f"serving on {server.url} (Ctrl-C to stop)")
            server.process.wait()
    finally:
        server.stop()
    return path


def _build(
    out: Path,
    timings: dict[str, float],
    train_minutes: float,
    quantize: bool,
    overwrite: bool,
    device: str,
    seed: int,
    init: str | None,
) -> tuple[Path, Path, Path]:
    """The route, the trained network, its export and the index, each built unless there
    (``overwrite``: all rebuilt); ``timings`` gets each stage's seconds. Returns the DATASET,
    MODEL_DIR and INDEX_DIR."""
    from evpr.datasets.simulate import simulate
    from evpr.learning.training.train import main as train_main
    from index_builder.build import main as build_main
    from model_export.export import main as export_main

    t = time.perf_counter()
    data = out / "data"
    _check_route_seed(data / "dataset.json", seed, overwrite)
    if _stage("simulate", data / "dataset.json", overwrite):
        simulate(data, preset="demo", seed=seed, overwrite=True)
    timings["simulate_s"] = time.perf_counter() - t

    t = time.perf_counter()
    run = out / "run"
    ckpt = run / "best.pt"
    if _stage("train", ckpt, overwrite):
        ckpt = train_main(
            dataset=data, out=run, preset="lite", max_minutes=train_minutes, device=device,
            init=init, overwrite=True,
        )  # fmt: skip
    timings["train_s"] = time.perf_counter() - t

    t = time.perf_counter()
    models = out / "models"
    if _stage("export", models / "model.json", overwrite):
        export_main(checkpoint=ckpt, out=models, dataset=data, quantize=quantize, overwrite=True)
    timings["export_s"] = time.perf_counter() - t

    t = time.perf_counter()
    index = out / "index"
    if _stage("index", index / "manifest.json", overwrite):
        build_main(
            dataset=data, traverse="daytime", split="test", images="rgb", models=models,
            out=index, overwrite=True,
        )  # fmt: skip
    timings["index_s"] = time.perf_counter() - t
    return data, models, index


def _replay_report(data: Path, url: str, sequence: int) -> dict:
    """The replays of the demo against the service at ``url``: retrieval, re-ranked, sequence,
    off the map and kidnapped, as ``report.json`` holds them (timings aside)."""
    from evpr.client import Localizer
    from evpr.demo.calibration import calibration_block, replay_kidnap, replay_off_map

    log.info("[replay] %s: sending the test-split queries of every traverse", url)
    with Localizer(url) as client:
        info = client.info()
        defaults = info["defaults"]
    depth = defaults["rerank_depth"]
    log.info("[replay] retrieval only, then re-ranking the top %d (the model's default)", depth)
    # the sessions re-rank as the service does by default: then their costs are fused
    seq = replay(data, url, rerank=bool(defaults["rerank"]), sequence=sequence)
    seq["method"] = defaults.get("sequence_resolved")
    report = {
        "retrieval": replay(data, url, rerank=False),
        "hybrid": replay(data, url, rerank=True),
        "sequence": seq,
        "rerank_depth": depth,
        "rerank_distance_weight": defaults.get("rerank_distance_weight"),
        "rerank_edge_weight": defaults.get("rerank_edge_weight"),
        "default_rerank": defaults.get("rerank"),
        "default_rerank_from": defaults.get("rerank_from"),
        "chance_r1": chance_r1(data),
        "runtime": {
            "backend": info["model"].get("backend"),
            "precision": info["model"].get("precision"),
            "how": (info["model"].get("runtime") or {}).get("how"),
        },
    }
    log.info("[replay] off the map (train-stretch queries) and kidnapped sessions")
    off_map = {
        "retrieval": replay_off_map(data, url, rerank=False),
        "hybrid": replay_off_map(data, url, rerank=True),
    }
    kidnap = replay_kidnap(data, url, sequence, bool(defaults["rerank"]))
    report["calibration"] = calibration_block(report, off_map, kidnap)
    return report


def cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m evpr.demo", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("demo"))
    p.add_argument("--train-minutes", type=float, default=6.0)
    p.add_argument("--no-quantize", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--keep-serving", action="store_true")
    p.add_argument("--device", default="auto")
    p.add_argument("--sequence", type=int, default=5, help="length of the sequence-matching replay")
    p.add_argument(
        "--init",
        default="pretrained",
        help="initial weights: pretrained (the shipped ones, default), a checkpoint, or none",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="route seed (0: the demo route; others: unseen routes)"
    )
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per replayed query otherwise

    try:
        main(
            a.out,
            train_minutes=a.train_minutes,
            quantize=not a.no_quantize,
            overwrite=a.overwrite,
            keep_serving=a.keep_serving,
            device=a.device,
            sequence=a.sequence,
            seed=a.seed,
            init=None if a.init == "none" else a.init,
        )
    except EvprError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
