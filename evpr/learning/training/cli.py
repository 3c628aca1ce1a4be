"""``evpr train``: train the cross-modal network (imports torch only inside the handler)."""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from pathlib import Path
from typing import Any


def _parse_set(items: list[str]) -> dict[str, Any]:
    from evpr.core.errors import EvprError

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise EvprError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.strip().replace("-", "_")] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip().replace("-", "_")] = value
    return out


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the network (triplets + hard negatives, L = L_triplet + L_cls)",
        description=(
            "Train the two-branch network of Ji et al. on a dataset. Writes best.pt (the "
            "final network: the retrieval stage's last checkpoint for lite, its best val "
            "Recall@1 for the other presets, --set select=...; then the re-ranker stage), "
            "last.pt (for --resume), metrics.jsonl, config.json, args.json and train.log into "
            "--out."
        ),
    )
    p.add_argument("--dataset", type=Path, required=True, help="dataset directory")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--preset", default="lite", choices=["lite", "paper", "tiny"])
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop after N steps in all (0: no training, the initial network validated and saved, e.g. the --init weights zero-shot)",
    )
    p.add_argument("--max-minutes", type=float, default=None, help="wall-time budget")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda[:N]")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    p.add_argument(
        "--positives",
        choices=["database", "same"],
        default=None,
        help="positive image: the database traverse's (daytime; default) or the same traverse's",
    )
    p.add_argument("--query-modality", default="event", choices=["event", "rgb", "aps"])
    p.add_argument("--database-modality", default="rgb", choices=["rgb", "aps", "event"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--optimizer", choices=["adam", "sgd"], default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument(
        "--threads", type=int, default=None, help="CPU threads (1 is faster on a busy 2-core box)"
    )
    p.add_argument("--cache-dir", type=Path, default=None, help="keep event frames here")
    p.add_argument("--vgg-weights", type=Path, default=None, help="local torchvision VGG16 .pth")
    p.add_argument(
        "--init",
        default=None,
        metavar="CKPT|pretrained",
        help="start both branches from a checkpoint or init file of the same architecture, or "
        "from the preset's shipped pretrained weights ('pretrained'; docs/training.md); the "
        "re-ranker stage starts from the re-ranker it carries, if any",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any ModelConfig / TrainConfig field (value parsed as JSON), e.g. --set n_neg=8",
    )
    p.add_argument(
        "--stage",
        choices=["all", "retrieval", "rerank"],
        default="all",
        help="all: retrieval, then the re-ranker on its shortlists (default); retrieval: the "
        "first alone; rerank: the re-ranker alone on --from CKPT (rerank_* --set options)",
    )
    p.add_argument(
        "--from",
        dest="from_checkpoint",
        type=Path,
        default=None,
        metavar="CKPT",
        help="with --stage rerank: the trained network whose re-ranker is trained",
    )
    p.add_argument("--overwrite", action="store_true", help="discard a previous run in --out")
    p.set_defaults(func=_handler)


def _handler(args: argparse.Namespace) -> int:
    from evpr.core.errors import EvprError
    from evpr.learning.training.train import main

    overrides = _parse_set(args.set)
    # options of their own (--lr, --seed, ...) and main()'s other parameters (argv)
    own = (set(vars(args)) | set(inspect.signature(main).parameters)) - {"set", "func", "overrides"}
    for key in overrides:
        if key in own:  # main() takes it as a parameter of its own: one way to set it
            flag = f"--{key.replace('_', '-')}"
            hint = f"use {flag} instead" if key in vars(args) else "not a config field"
            raise EvprError(f"--set {key}=...: {hint}")
    if args.batch_size is not None:
        overrides["batch_size"] = args.batch_size
    best = main(
        dataset=args.dataset,
        out=args.out,
        preset=args.preset,
        max_steps=args.max_steps,
        max_minutes=args.max_minutes,
        epochs=args.epochs,
        device=args.device,
        resume=args.resume,
        positives=args.positives,
        query_modality=args.query_modality,
        database_modality=args.database_modality,
        seed=args.seed,
        optimizer=args.optimizer,
        lr=args.lr,
        overwrite=args.overwrite,
        cache_dir=args.cache_dir,
        vgg_weights=args.vgg_weights,
        init=args.init,
        threads=args.threads,
        stage=args.stage,
        from_checkpoint=args.from_checkpoint,
        argv=["evpr", *sys.argv[1:]],
        **overrides,
    )
    print(best)
    return 0
