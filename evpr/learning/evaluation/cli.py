"""``evpr evaluate``: Tables II and III of the paper for trained checkpoints.

Imports nothing heavy at module level (torch and faiss load inside the handler).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _ints(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 1,2,5,10, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return vals


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 10,25,50, got {text!r}") from None
    if not vals or min(vals) <= 0:
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return vals


def register(subparsers) -> None:
    """Add ``evpr evaluate`` to the top-level subparsers."""
    p = subparsers.add_parser(
        "evaluate",
        help="Recall@N tables (the paper's Tables II and III) for trained checkpoints",
        description=(
            "Database: the test split of 'daytime'; queries: the test split of every "
            "traverse; correct within 35 m; Recall@N for N = 1, 5, 10, 15, 20, 30, with "
            "the chance level. Writes results.json, tables.md and recall_curves.png in --out."
        ),
    )
    p.add_argument("--dataset", type=Path, required=True, help="dataset directory")
    p.add_argument(
        "--cross-modal",
        type=Path,
        required=True,
        metavar="CKPT",
        help="cross-modal (event -> RGB) checkpoint or RUN_DIR",
    )
    p.add_argument(
        "--rgb", type=Path, metavar="CKPT", help="baseline RGB(camera) -> RGB checkpoint"
    )
    p.add_argument(
        "--aps", type=Path, metavar="CKPT", help="baseline RGB(DAVIS APS) -> APS checkpoint"
    )
    p.add_argument(
        "--events", type=Path, metavar="CKPT", help="baseline events -> events checkpoint"
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--rerank-k",
        default="auto",
        metavar="K",
        help="candidates re-ranked by the classifier (default: auto = chosen on the val split)",
    )
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument(
        "--sequence",
        type=_ints,
        metavar="L[,L...]",
        help="sequence-matching rows for these lengths, e.g. 1,2,5,10 (docs/sequences.md)",
    )
    p.add_argument(
        "--windows",
        type=_floats,
        metavar="MS[,MS...]",
        help="temporal-window ensemble of these window lengths in ms, e.g. 10,25,50",
    )
    p.add_argument(
        "--sequence-method",
        default="auto",
        choices=("auto", "hmm", "seqslam"),
        help="sequence matching (auto: seqslam, the database being an ordered traverse)",
    )
    p.add_argument(
        "--sequence-costs",
        default="auto",
        choices=("auto", "distance", "fused"),
        help="what sequence matching ranks by: squared distances, or fused with the re-ranker's "
        "logits (auto: as the service does by default with this checkpoint)",
    )
    p.add_argument(
        "--no-map-scale",
        dest="map_scale",
        action="store_false",
        help="skip the map-scale rows (the same queries against the whole daytime traverse)",
    )
    p.add_argument("--overwrite", action="store_true", help="redo an existing --out")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from evpr.core.errors import EvprError
    from evpr.learning.evaluation.evaluate import main
    from evpr.learning.evaluation.report import markdown_report

    ckpts = {"cross_modal": args.cross_modal}
    for role in ("rgb", "aps", "events"):
        if getattr(args, role) is not None:
            ckpts[role] = getattr(args, role)
    k = args.rerank_k
    if k != "auto":
        try:
            k = int(k)
        except ValueError:
            raise EvprError(f"--rerank-k must be an integer or 'auto', got {k!r}") from None
    out = main(
        dataset=args.dataset,
        checkpoints=ckpts,
        out=args.out,
        rerank_k=k,
        split=args.split,
        device=args.device,
        overwrite=args.overwrite,
        batch_size=args.batch_size,
        sequence=args.sequence,
        windows_ms=args.windows,
        sequence_method=args.sequence_method,
        sequence_costs=args.sequence_costs,
        map_scale=args.map_scale,
    )
    import json

    print(markdown_report(json.loads((out / "results.json").read_text())))
    print(f"wrote {out}")
    return 0
