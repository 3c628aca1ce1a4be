"""Every inference runtime side by side: both branches of each preset, one run, one table.

For each preset (default ``lite`` and ``paper``) a randomly initialised network is exported with
``--quantize`` (or ``--models`` gives exported MODEL_DIRs), then for every runtime this CPU runs
(ONNX Runtime fp32/int8, OpenVINO fp32/bf16/int8; :mod:`evpr.runtime.selection`) the table gives

- ``event ms``: the event branch at batch 1 (one query), the median of runs (one runtime
  loaded at a time, ``--budget`` seconds shared out);
- ``image/s``: the image branch at ``--batch`` images a call (an index build);
- ``max rel``: max |x - ref| / max |ref| of both branches' outputs against ONNX Runtime fp32 on
  the dataset's test inputs;
- ``R@1`` and ``dR@1``: the export's Recall@1 (35 m) on its recall queries and the change against
  ONNX Runtime fp32 (random weights: only the change means anything);
- ``gate``: whether ``auto`` may pick it, and ``*`` on the one it picks.

Without ``--dataset`` a tiny route is simulated in the scratch directory for calibration and
recall. Threads: ``--threads`` (default 2, the service's two cores).

    .venv/bin/python benchmarks/bench_runtime.py [--presets lite paper] [--budget 10]
        [--threads 2] [--dataset DATASET] [--models MODEL_DIR ...] [--recall-queries 100]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _export(preset: str, dataset: Path, scratch: Path, threads: int, recall_q: int) -> Path:
    from evpr.learning.model import CrossModalNet, get_preset
    from evpr.learning.model.checkpoint import save_checkpoint
    from model_export.export import main as export_main

    ckpt = save_checkpoint(scratch / f"{preset}.pt", CrossModalNet(get_preset(preset)))
    return export_main(
        checkpoint=ckpt,
        out=scratch / f"models-{preset}",
        dataset=dataset,
        quantize=True,
        calib_samples=32,
        recall_queries=recall_q,
        recall_database=max(20, recall_q // 2),
        threads=threads,
    )


def bench_models(models: Path, dataset: Path | None, threads: int, budget_s: float, batch: int):
    """One row per runtime of ``models`` (:func:`evpr.runtime.selection.measure`, interleaved
    rounds), with the export's Recall@1 figures."""
    from evpr.runtime.models import read_model_json
    from evpr.runtime.selection import measure, runtimes_here, synthetic_inputs
    from model_export.inputs import query_and_database

    meta = read_model_json(models)
    if dataset is not None:
        q, d = query_and_database(dataset, meta["preprocess"], meta["modality"], 8, batch)
        ev, im = q.array(), d.array()
    else:
        ev, im = synthetic_inputs(meta["preprocess"], 8, batch)
    rec = meta.get("runtime") or {}
    recorded = {f"{r['backend']}/{r['precision']}": r for r in rec.get("candidates", [])}
    choice = rec.get("choice") or {}
    rows = measure(models, meta, runtimes_here(meta, models), ev, im, threads, budget_s, 200)
    for row in rows:
        key = f"{row['backend']}/{row['precision']}"
        r = recorded.get(key) or {}
        row.update(
            preset=meta.get("preset"),
            runtime=key,
            image_per_s=1e3 / row["image_ms_per_image"],
            recall_at_1=r.get("recall_at_1"),
            delta_recall=None if r.get("recall_drop") is None else 0.0 - r["recall_drop"],
            admitted=r.get("admitted"),
            chosen=key == f"{choice.get('backend')}/{choice.get('precision')}",
        )
    return rows


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_table(rows: list[dict]) -> None:
    print("| preset | runtime | event ms (batch 1) | image/s | max rel | R@1 | dR@1 | gate |")
    print("|---|---|---:|---:|---:|---:|---:|---|")
    for r in rows:
        gate = {True: "ok", False: "out", None: "-"}[r["admitted"]] + (" *" if r["chosen"] else "")
        print(
            f"| {r['preset']} | {r['runtime']} | {r['event_ms']:.2f} | {r['image_per_s']:.1f} | "
            f"{r['max_rel']:.1e} | {_fmt(r['recall_at_1'], '.3f')} | "
            f"{_fmt(r['delta_recall'], '+.3f')} | {gate} |"
        )


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--presets", nargs="+", default=["lite", "paper"])
    ap.add_argument("--models", nargs="+", type=Path, help="exported MODEL_DIRs instead of presets")
    ap.add_argument("--dataset", type=Path, help="calibration, parity and recall inputs")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--budget", type=float, default=10.0, help="seconds of event-branch runs, all runtimes"
    )
    ap.add_argument("--batch", type=int, default=16, help="images per call of the image branch")
    ap.add_argument("--recall-queries", type=int, default=100)
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = ap.parse_args()

    from evpr.runtime.backends import cpu_fingerprint

    with tempfile.TemporaryDirectory(prefix="evpr-bench-runtime-") as tmp:
        scratch = Path(tmp)
        dataset = args.dataset
        if dataset is None:
            from evpr.datasets.simulate import simulate

            dataset = simulate(scratch / "route", preset="tiny", seed=0)
        models = args.models or [
            _export(p, dataset, scratch, args.threads, args.recall_queries) for p in args.presets
        ]
        rows = [
            r
            for m in models
            for r in bench_models(m, dataset, args.threads, args.budget, args.batch)
        ]
    fp = cpu_fingerprint()
    print(
        f"\n{fp['cpu']}, {fp['cores']} cores, flags {' '.join(fp['flags'])}; {args.threads} threads;"
        f" onnxruntime {fp['onnxruntime']}, openvino {fp['openvino'] or 'not installed'}\n"
    )
    print_table(rows)
    if args.json:
        args.json.write_text(json.dumps({"machine": fp, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
