"""The ``evpr`` console script: one entry point, one subcommand per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its parser(s) and sets
``func`` to a handler taking the parsed ``argparse.Namespace``. Stage CLI modules import
nothing heavy at module level (torch, onnxruntime, faiss are imported inside handlers), so
``evpr --help`` stays fast and ``evpr serve`` works without torch installed.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from evpr import __version__
from evpr.core.errors import EvprError

# subcommand -> module defining register(subparsers)
STAGES: dict[str, str] = {
    "events": "evpr.events.cli",
    "dataset": "evpr.datasets.cli",
    "simulate": "evpr.datasets.simulate.cli",
    "train": "evpr.learning.training.cli",
    "evaluate": "evpr.learning.evaluation.cli",
    "export": "model_export.cli",
    "index": "index_builder.cli",
    "serve": "service.cli",
    "localize": "evpr.client.cli",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="evpr", description="Cross-modal place recognition of event queries in RGB databases."
    )
    parser.add_argument("--version", action="version", version=f"evpr {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in STAGES.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # an optional extra (torch, onnxruntime...) is missing
            stub = sub.add_parser(name, help=f"(unavailable: {exc.name} is not installed)")
            stub.set_defaults(func=_missing(name, exc.name))
            continue
        mod.register(sub)
    return parser


def _missing(name: str, package: str | None):
    def handler(args: argparse.Namespace) -> int:
        raise EvprError(
            f"'evpr {name}' needs the package {package!r}; install evpr[train] or evpr[serve]"
        )

    return handler


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except EvprError as exc:
        print(f"evpr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"evpr {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
