"""``evpr dataset {info,check,preview,import-brisbane,altworld}``.

Thin CLI: each handler imports its stage module when run, so ``evpr --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from evpr.core.errors import EvprError


def _info(args: argparse.Namespace) -> int:
    from evpr.datasets.info import format_info, info

    summary = info(args.dir, database=args.database)
    print(json.dumps(summary, indent=2) if args.json else format_info(summary))
    return 0


def _check(args: argparse.Namespace) -> int:
    from evpr.datasets.check import check

    rep = check(args.dir, window_us=int(args.window_ms * 1000) if args.window_ms else None)
    if rep.ok:
        print(f"{rep.root}: OK ({rep.n_samples} samples, {rep.n_events:,} events)")
        return 0
    print(f"{rep.root}: {len(rep.problems)} problem(s):", file=sys.stderr)
    for p in rep.problems:
        print(f"  - {p}", file=sys.stderr)
    return 1


def _preview(args: argparse.Namespace) -> int:
    from evpr.datasets.preview import main

    out = main(
        args.dir, out=args.out, places=args.places, traverses=args.traverses, split=args.split
    )
    print(out)
    return 0


def _parse_offsets(items: list[str]) -> dict[str, float]:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise EvprError(f"--video-beginning expects TRAVERSE=SECONDS, got {item!r}") from None
    return out


def _parse_size(text: str) -> tuple[int, int] | None:
    """``--rgb-size``: ``'native'`` (None) or a size in the one syntax of
    :func:`evpr.events.types.parse_sensor`."""
    from evpr.events.types import parse_sensor

    return None if text.strip().lower() == "native" else parse_sensor(text, what="--rgb-size")


def _import_brisbane(args: argparse.Namespace) -> int:
    from evpr.datasets.brisbane import main

    if args.bags is None and args.parquet is None:
        raise EvprError("import-brisbane needs --bags (and/or --parquet for the events)")
    out = main(
        bags=args.bags,
        nmea=args.nmea,
        out=args.out,
        videos=args.videos,
        parquet=args.parquet,
        traverses=args.traverses,
        spacing_m=args.spacing_m,
        video_beginning=_parse_offsets(args.video_beginning),
        rgb_size=_parse_size(args.rgb_size),
        split_gap_m=args.split_gap_m,
        overwrite=args.overwrite,
    )
    print(out)
    return 0


def _altworld(args: argparse.Namespace) -> int:
    from evpr.datasets.altworld import generate

    out = generate(
        args.out,
        seed=args.seed,
        places=args.places,
        traverses=tuple(args.traverses) if args.traverses else None,
        overwrite=args.overwrite,
        workers=args.workers,
    )
    print(out)
    return 0


def register(subparsers) -> None:
    """Add ``dataset`` and its subcommands to the top-level parser."""
    p = subparsers.add_parser("dataset", help="inspect, check, preview and import datasets")
    sub = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    s = sub.add_parser("info", help="summary table per traverse and split, and the chance level")
    s.add_argument("dir", type=Path)
    s.add_argument("--database", default="daytime", help="database traverse for the chance level")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(func=_info)

    s = sub.add_parser(
        "check", help="find what is wrong with a dataset (exit 1 naming each problem)"
    )
    s.add_argument("dir", type=Path)
    s.add_argument(
        "--window-ms", type=float, default=None, help="event window per sample (default 25)"
    )
    s.set_defaults(func=_check)

    s = sub.add_parser("preview", help="RGB, APS and event frame per traverse for a few places")
    s.add_argument("dir", type=Path)
    s.add_argument("--out", type=Path, default=Path("preview.png"))
    s.add_argument("--places", type=int, default=4, help="number of places (rows)")
    s.add_argument("--traverses", nargs="+", default=None, help="default: all")
    s.add_argument("--split", default=None, help="take places from this split only")
    s.set_defaults(func=_preview)

    s = sub.add_parser("import-brisbane", help="convert Brisbane-Event-VPR (rosbags, NMEA, videos)")
    s.add_argument("--bags", type=Path, default=None, help="directory of dvs_vpr_*.bag")
    s.add_argument(
        "--nmea", type=Path, required=True, help="directory of <date>_<time>-<traverse>*.nmea"
    )
    s.add_argument(
        "--videos", type=Path, default=None, help="directory of the consumer-camera videos"
    )
    s.add_argument(
        "--parquet", type=Path, default=None, help="take events from dvs_vpr_*.parquet here"
    )
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--traverses", nargs="+", default=None, help="default: every one found")
    s.add_argument("--spacing-m", type=float, default=None, help="sample spacing along the route")
    s.add_argument(
        "--video-beginning",
        action="append",
        metavar="TRAVERSE=SECONDS",
        help="override the ROS time of a traverse's first video frame (repeatable)",
    )
    s.add_argument(
        "--rgb-size", default="346x260", help="consumer frames resized to WxH, or 'native'"
    )
    s.add_argument("--split-gap-m", type=float, default=0.0, help="route left out between splits")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=_import_brisbane)

    s = sub.add_parser(
        "altworld",
        help="generate a route of the second, independent synthetic world (validation only)",
        description=(
            "A winding street of box buildings, rasterised with its own facades, lights, cameras "
            "and event model: another generator than `evpr simulate`, so that zero-shot transfer "
            "to it says whether weights travel. Never train on it. docs/simulator.md."
        ),
    )
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--places", type=int, default=300, help="places 10 m apart (default 300)")
    s.add_argument("--traverses", nargs="+", default=None, help="default: all five")
    s.add_argument("--workers", type=int, default=None, help="processes (default: the CPUs)")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=_altworld)
