"""``evpr simulate``: generate the synthetic route (the embedded default dataset).

Thin CLI: the simulator is imported when the command runs, so ``evpr --help`` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path

#: The presets of :data:`evpr.datasets.simulate.randomise.RANDOMISATIONS` (named here so that
#: ``evpr --help`` does not import the simulator; a test checks the two agree).
RANDOMISATION_NAMES = ("none", "sensors", "fleet", "scene", "city", "full")


def _simulate(args: argparse.Namespace) -> int:
    from evpr.datasets.simulate import simulate

    out = simulate(
        args.out,
        preset=args.preset,
        places=args.places,
        traverses=args.traverses,
        seed=args.seed,
        overwrite=args.overwrite,
        workers=args.workers,
        randomise=args.randomise,
    )
    print(out)
    return 0


def register(subparsers) -> None:
    """Add ``simulate`` to the ``evpr`` command line."""
    p = subparsers.add_parser(
        "simulate",
        help="generate the synthetic Brisbane-like route (events, APS, RGB, GPS)",
        description=(
            "Render a procedural street route driven several times under the Brisbane-Event-VPR "
            "illumination scenarios (daytime, sunset1, sunset2, sunrise, morning, night): DAVIS346 "
            "events from a DVS model over 1 kHz sub-frames, DAVIS APS frames, consumer-camera "
            "frames and GPS, written in the evpr dataset format. Deterministic for a seed. "
            "See docs/simulator.md."
        ),
    )
    p.add_argument("--out", type=Path, required=True, help="dataset directory to create")
    p.add_argument(
        "--preset",
        default="demo",
        choices=["demo", "tiny"],
        help="demo: 3.2 km, 304 places, 6 traverses; tiny: 55 places, daytime + night (tests)",
    )
    p.add_argument("--places", type=int, default=None, help="places (samples per traverse)")
    p.add_argument(
        "--traverses",
        nargs="+",
        default=None,
        metavar="NAME",
        help="traverses to drive (default: the preset's)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all CPUs)")
    p.add_argument(
        "--randomise",
        default="none",
        choices=RANDOMISATION_NAMES,
        help="domain randomisation: none (today's look, the default), sensors (the DVS "
        "thresholds, noise and bandwidth, and the cameras' optics, tone and colour drawn per "
        "route), fleet (the same, with the DVS drawn per traverse: each traverse another "
        "robot's event camera), scene (the street grammar and materials drawn per route, the "
        "sun, weather and city lights per traverse), city (the same, with the streets' widths, "
        "heights, trees and materials drawn per district) or full (sensors and scene); "
        "docs/simulator.md",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.set_defaults(func=_simulate)
