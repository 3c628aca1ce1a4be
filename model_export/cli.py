"""``evpr export``: checkpoint -> MODEL_DIR (ONNX graphs + model.json), and ``--verify``.

    evpr export --checkpoint CKPT --out MODEL_DIR [--dataset DIR] [--quantize] [--overwrite]
    evpr export --verify MODEL_DIR [--dataset DIR]

Nothing heavy (torch, onnxruntime) is imported at module level.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from evpr.core.errors import EvprError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="export a checkpoint to ONNX (with parity check), or verify an export",
        description="Export the event branch, image branch and reranker of a checkpoint to "
        "ONNX, check ONNX Runtime against PyTorch on real inputs, optionally add int8 "
        "branches; or re-check an exported MODEL_DIR (--verify). See docs/export.md.",
    )
    p.add_argument("--checkpoint", type=Path, metavar="CKPT", help="checkpoint (evpr train)")
    p.add_argument("--out", type=Path, metavar="MODEL_DIR", help="model directory to write")
    p.add_argument("--verify", type=Path, metavar="MODEL_DIR", help="re-check MODEL_DIR")
    p.add_argument(
        "--dataset",
        type=Path,
        metavar="DIR",
        help="dataset for the parity inputs (test split) and int8 calibration (train split); "
        "without it parity uses synthetic inputs",
    )
    p.add_argument("--quantize", action="store_true", help="also write int8 QDQ branches")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: exporter's)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing MODEL_DIR")
    p.add_argument(
        "--parity-samples",
        type=int,
        default=32,
        metavar="N",
        help="test queries and database images in the parity check (default 32)",
    )
    p.add_argument(
        "--calib-samples",
        type=int,
        default=64,
        metavar="N",
        help="int8 calibration inputs per branch (default 64)",
    )
    p.add_argument(
        "--recall-queries",
        type=int,
        default=500,
        metavar="N",
        help="cap on the queries of the int8 Recall@1 check (default 500)",
    )
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    if args.verify is not None:
        if args.checkpoint or args.out or args.quantize:
            raise EvprError("--verify MODEL_DIR takes no --checkpoint, --out or --quantize")
        from model_export.checks import verify

        rep = verify(args.verify, dataset=args.dataset, threads=args.threads)
        print(summary(rep))
        return 0
    if args.checkpoint is None or args.out is None:
        raise EvprError("give --checkpoint CKPT --out MODEL_DIR (or --verify MODEL_DIR)")
    from model_export.export import main

    out = main(
        checkpoint=args.checkpoint,
        out=args.out,
        dataset=args.dataset,
        quantize=args.quantize,
        opset=args.opset,
        overwrite=args.overwrite,
        parity_queries=args.parity_samples,
        parity_database=args.parity_samples,
        calib_samples=args.calib_samples,
        recall_queries=args.recall_queries,
        threads=args.threads,
    )
    meta = json.loads((out / "model.json").read_text())
    print(summary({"model_dir": str(out), "inputs": meta["parity"]["inputs"], **meta}))
    return 0


def summary(rep: dict) -> str:
    """A few lines on a verify report or a model.json."""
    lines = [f"model dir: {rep['model_dir']}"]
    inp = rep.get("inputs") or {}
    par = rep.get("parity") or {}
    if par:
        rel = max(
            par[b][o]["max_rel"]
            for b in ("event_branch", "image_branch")
            for o in ("retrieval", "classification")
        )
        lines.append(
            f"fp32 parity: {'passed' if par.get('passed') else 'FAILED'} on {inp.get('n_query')} "
            f"queries / {inp.get('n_database')} images ({inp.get('source')} inputs); "
            f"max rel error {rel:.1e} (tol {par['tolerance']['rtol']}), "
            f"top-{par['ranking']['k']} ranking changes {par['ranking']['n_changed']}"
        )
    q8 = rep.get("int8_parity") or (rep.get("quantization") or {}).get("parity")
    if q8:
        lines.append(
            f"int8 parity: retrieval min cosine {q8['event_branch']['retrieval']['min_cosine']:.5f}"
            f" (event) / {q8['image_branch']['retrieval']['min_cosine']:.5f} (image), top-10 "
            f"overlap {q8['ranking']['mean_overlap']:.3f}"
        )
    r = (rep.get("quantization") or {}).get("recall_at_1")
    if r:
        lines.append(
            f"Recall@1 (35 m, {r['n_queries']} queries): fp32 {r['fp32']:.3f}, int8 {r['int8']:.3f}"
            f" (drop {r['drop']:+.3f})"
        )
    rt = rep.get("runtime") or {}
    for row in rt.get("candidates") or []:
        recall = row.get("recall_at_1")
        lines.append(
            f"  {row['backend'] + '/' + row['precision']:<20} event {row['event_ms']:8.2f} ms"
            f"  image {row['image_ms_per_image']:8.2f} ms/img  max rel {row['max_rel']:.1e}"
            f"  R@1 {'-' if recall is None else f'{recall:.3f}'}"
            f"  {'ok' if row.get('admitted') else 'gated out'}: {row.get('reason')}"
        )
    if "serving_precision" in rep:
        backend = rep.get("serving_backend") or "onnxruntime"
        lines.append(f"serving default: {backend}/{rep['serving_precision']}")
    return "\n".join(lines)
