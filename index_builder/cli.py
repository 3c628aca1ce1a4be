"""``evpr index build|info|add|remove|verify``. Nothing heavy is imported at module level."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers) -> None:
    """Add ``evpr index`` and its subcommands to ``subparsers``."""
    p = subparsers.add_parser(
        "index", help="build, inspect, update (add, remove) and verify the database index"
    )
    sub = p.add_subparsers(dest="index_command", metavar="SUBCOMMAND", required=True)
    _register_build(sub)
    _register_updates(sub)


CSV_HELP = "CSV: path,lat,lon[,id,timestamp,route,position] (a position needs a route)"


def _register_build(sub) -> None:
    """``evpr index build``: its sources, models and FAISS factory, runtime and resumption."""
    b = sub.add_parser(
        "build",
        help="embed a database of images and write an INDEX_DIR",
        description="Embed the images of a dataset traverse (--dataset) or of a CSV "
        "(--images-csv: a header row, columns path, lat, lon and optional id, timestamp, route, "
        "position; docs/index.md) with MODEL_DIR's image branch and write the FAISS index, "
        "float16 features, edge maps, SQLite metadata and manifest.",
    )
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", type=Path, metavar="DIR", help="dataset directory")
    src.add_argument(
        "--images-csv",
        type=Path,
        metavar="FILE",
        help=CSV_HELP,
    )
    b.add_argument("--traverse", default="daytime", help="dataset traverse (default daytime)")
    b.add_argument("--split", default="test", help="train, val, test or all (default test)")
    b.add_argument("--images", choices=("rgb", "aps"), default="rgb", help="image kind (rgb)")
    b.add_argument("--models", type=Path, required=True, metavar="MODEL_DIR")
    b.add_argument("--out", type=Path, required=True, metavar="INDEX_DIR")
    b.add_argument(
        "--factory",
        default="Flat",
        help="FAISS factory string: Flat (exact, default), HNSW32, PCAW256,IVF1024,PQ32 ...",
    )
    b.add_argument("--batch-size", type=int, default=16, help="images per inference call (16)")
    b.add_argument("--shard-size", type=int, default=1024, help="images per resumable shard")
    b.add_argument("--threads", type=int, default=None, help="inference threads")
    b.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "int8"),
        default="auto",
        help="inference precision (auto: the fastest that passes the Recall@1 gate)",
    )
    b.add_argument(
        "--backend",
        choices=("auto", "onnxruntime", "openvino"),
        default="auto",
        help="inference backend (openvino: pip install 'evpr[openvino]')",
    )
    b.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="embed on Ray: a local Ray without ADDRESS, else a cluster (auto, ray://head:10001); "
        "needs pip install 'evpr[scale]'",
    )
    b.add_argument(
        "--workers",
        type=int,
        default=None,
        help="with --ray: embedding actors, each of --threads CPUs (default 2)",
    )
    b.add_argument("--train-size", type=int, default=None, help="descriptors to train IVF/PCA on")
    b.add_argument("--search-params", default=None, help="e.g. nprobe=32 or efSearch=128")
    b.add_argument("--skip-bad", action="store_true", help="skip missing/unreadable images")
    b.add_argument("--overwrite", action="store_true", help="rebuild an existing INDEX_DIR")
    b.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="reuse the shards of an interrupted build with the same models and images",
    )
    b.set_defaults(func=_build)


def _register_updates(sub) -> None:
    """``evpr index info|add|remove|verify``: read an INDEX_DIR or write a new version of it."""
    i = sub.add_parser("info", help="summary of an INDEX_DIR")
    i.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    i.set_defaults(func=_info)

    a = sub.add_parser("add", help="add images to an INDEX_DIR (a new version, no rebuild)")
    a.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    a.add_argument(
        "--images-csv",
        type=Path,
        required=True,
        help=CSV_HELP,
    )
    a.add_argument("--models", type=Path, required=True, metavar="MODEL_DIR")
    a.add_argument("--batch-size", type=int, default=16)
    a.add_argument("--threads", type=int, default=None, help="inference threads")
    a.add_argument("--skip-bad", action="store_true", help="skip missing/unreadable images")
    a.set_defaults(func=_add)

    r = sub.add_parser("remove", help="remove images from an INDEX_DIR by id (a new version)")
    r.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    r.add_argument("--ids", nargs="*", default=[], help="image ids (comma-separated allowed)")
    r.add_argument("--ids-file", type=Path, help="a file of ids, one a line")
    r.add_argument("--missing-ok", action="store_true", help="ignore ids the index lacks")
    r.set_defaults(func=_remove)

    v = sub.add_parser("verify", help="check an INDEX_DIR's files (and its models)")
    v.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    v.add_argument("--models", type=Path, default=None, metavar="MODEL_DIR")
    v.set_defaults(func=_verify)


def _build(args: argparse.Namespace) -> int:
    from index_builder.build import main

    out = main(
        dataset=args.dataset,
        traverse=args.traverse,
        split=None if args.split == "all" else args.split,
        images=args.images,
        images_csv=args.images_csv,
        models=args.models,
        out=args.out,
        factory=args.factory,
        batch_size=args.batch_size,
        skip_bad=args.skip_bad,
        overwrite=args.overwrite,
        shard_size=args.shard_size,
        threads=args.threads,
        precision=args.precision,
        backend=args.backend,
        resume=args.resume,
        train_size=args.train_size,
        search_params=args.search_params,
        ray=args.ray,
        workers=args.workers,
    )
    print(out)
    return 0


def _add(args: argparse.Namespace) -> int:
    from index_builder.update import add

    print(
        add(
            args.index_dir,
            args.images_csv,
            args.models,
            batch_size=args.batch_size,
            threads=args.threads,
            skip_bad=args.skip_bad,
        )
    )
    return 0


def _remove(args: argparse.Namespace) -> int:
    from evpr.core.errors import IndexDirError
    from index_builder.update import read_ids, remove

    ids = read_ids(args.ids, args.ids_file)
    if not ids:
        raise IndexDirError("give the ids to remove: --ids ID [ID ...] or --ids-file FILE")
    print(remove(args.index_dir, ids, missing_ok=args.missing_ok))
    return 0


def _info(args: argparse.Namespace) -> int:
    from index_builder.info import format_info, info

    d = info(args.index_dir)
    print(json.dumps(d, indent=2) if args.json else format_info(d))
    return 0


def _verify(args: argparse.Namespace) -> int:
    from index_builder.verify import verify

    problems = verify(args.index_dir, args.models)
    if problems:
        for p in problems:
            print(f"FAIL {p}")
        return 1
    extra = f" and matches {args.models}" if args.models else ""
    print(f"OK {args.index_dir}: checksums, counts and dimensions agree{extra}")
    return 0
