"""``evpr localize FILE --url URL``: send a window of a recording to the service, print matches."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path


def _sensor(text: str) -> tuple[int, int]:
    """``--sensor WxH`` (:func:`evpr.events.types.parse_sensor`), an argparse error if bad."""
    from evpr.core.errors import EvprError
    from evpr.events.types import parse_sensor

    try:
        return parse_sensor(text)
    except EvprError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@contextlib.contextmanager
def _reaching(url: str):
    """Transport errors (httpx) as an :class:`EvprError` naming the service's URL."""
    from evpr.core.errors import EvprError

    try:
        yield
    except EvprError:
        raise
    except Exception as exc:  # httpx transport errors
        raise EvprError(f"cannot reach {url}: {exc}") from None


def _windows(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--windows-ms must be comma-separated numbers, got {text!r}"
        ) from None
    if not vals or any(not v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"--windows-ms needs positive lengths, got {text!r}")
    return vals


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "localize",
        help="localise a recording's event window with a running service",
        description="Reads FILE (any format `evpr events info` knows), takes the window ending "
        "at --at (default: the last event), sends it to POST /localize, prints the ranked matches. "
        "With --every-ms (or --sequence), streams the whole recording in one session instead and "
        "writes the track as CSV and GeoJSON (docs/sequences.md).",
    )
    p.add_argument("file", type=Path)
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--sensor", type=_sensor, help="WIDTHxHEIGHT when the file does not say")
    p.add_argument("--at", type=int, dest="t_end_us", help="window end, microseconds")
    p.add_argument("--window-ms", type=float, default=25.0)
    p.add_argument("--top-k", type=int, default=5)
    p.add_argument(
        "--rerank",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="re-rank with the classifier (--no-rerank: retrieval order; default: the service's)",
    )
    p.add_argument(
        "--windows-ms",
        type=_windows,
        help="temporal-window ensemble: comma-separated window lengths, e.g. 10,25,50",
    )
    p.add_argument(
        "--every-ms", type=float, help="track: send the window ending every EVERY_MS of FILE"
    )
    p.add_argument(
        "--sequence",
        type=int,
        help="track: queries each sequence estimate rests on (default 10 with --every-ms)",
    )
    p.add_argument(
        "--sequence-method",
        choices=("auto", "hmm", "seqslam"),
        help="track: sequence matching (default: the service's)",
    )
    p.add_argument(
        "--out",
        type=Path,
        help="track: write OUT.csv and OUT.geojson (default: FILE's name + .track, here)",
    )
    p.add_argument(
        "--fix-threshold",
        type=float,
        help="an answer is a fix when its p_correct is at least this (0..1; default: the "
        "service's, EVPR_FIX_THRESHOLD or model.json's)",
    )
    p.add_argument("--session", help="track: session id (default: a fresh random one)")
    p.add_argument("--api-key", help="Bearer key (default: env EVPR_API_KEY)")
    p.add_argument("--json", action="store_true", help="print the whole response as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import dataclasses
    import os

    from evpr.client.localizer import Localizer
    from evpr.core.errors import EvprError
    from evpr.events.readers import read_last_window, read_window

    if not args.window_ms > 0:
        raise EvprError(f"--window-ms must be positive, got {args.window_ms}")
    if args.top_k < 1:
        raise EvprError(f"--top-k must be at least 1, got {args.top_k}")
    if args.fix_threshold is not None and not 0.0 <= args.fix_threshold <= 1.0:
        raise EvprError(f"--fix-threshold must be in [0, 1], got {args.fix_threshold}")
    if args.every_ms is not None or args.sequence is not None:
        return _track(args)
    # streamed: memory holds a chunk of the file and the window, whatever the file's size
    longest = max(args.windows_ms) if args.windows_ms else args.window_ms
    span = int(longest * 1000)
    if args.t_end_us is not None:
        t_end = args.t_end_us
        window = read_window(args.file, t_end - span, t_end, sensor=args.sensor)
    else:
        window, t_end = read_last_window(args.file, span, sensor=args.sensor)
        if t_end is None:
            raise EvprError(f"{args.file}: no events")
    if len(window) == 0:
        raise EvprError(f"{args.file}: no events in the {args.window_ms} ms before t={t_end} us")
    api_key = args.api_key or os.environ.get("EVPR_API_KEY")
    with Localizer(args.url, api_key=api_key) as loc, _reaching(args.url):
        res = loc.localize(
            window,
            top_k=args.top_k,
            rerank=args.rerank,
            t_end_us=t_end,
            window_ms=None if args.windows_ms else args.window_ms,
            windows_ms=args.windows_ms,
            fix_threshold=args.fix_threshold,
        )
    if args.json:
        print(json.dumps(dataclasses.asdict(res), default=str, indent=2))
        return 0
    loc_ = res.location
    p = f"{loc_.p_correct:.3f}" if loc_.p_correct is not None else "-"
    print(
        f"location  lat {loc_.lat:.6f}  lon {loc_.lon:.6f}  p_correct {p}  "
        f"{'fix' if res.fix.fix else 'NO FIX'}  confidence {loc_.confidence:.2f}"
        f"  ({res.window['events']} events, {res.timings_ms.get('total', 0):.1f} ms)"
    )
    if res.fix.reason:
        print(f"          {res.fix.reason}")
    print(f"{'rank':>4}  {'id':<24} {'lat':>11} {'lon':>11} {'distance':>9} {'score':>6}")
    for m in res.matches:
        score = f"{m.rerank_score:.3f}" if m.rerank_score is not None else "-"
        print(
            f"{m.rank:>4}  {m.id:<24} {m.lat:>11.6f} {m.lon:>11.6f} "
            f"{m.retrieval_distance:>9.4f} {score:>6}"
        )
    return 0


def _track(args: argparse.Namespace) -> int:
    """``--every-ms``: the whole recording through one session; the track as CSV + GeoJSON."""
    import os

    from evpr.client.localizer import Localizer
    from evpr.client.track import track_file, write_csv, write_geojson
    from evpr.core.errors import EvprError

    every = args.every_ms if args.every_ms is not None else 100.0
    sequence = args.sequence if args.sequence is not None else 10
    if not every > 0:
        raise EvprError(f"--every-ms must be positive, got {every}")
    if sequence < 1:
        raise EvprError(f"--sequence must be at least 1, got {sequence}")
    out = args.out or Path(args.file.name + ".track")
    api_key = args.api_key or os.environ.get("EVPR_API_KEY")
    with Localizer(args.url, api_key=api_key) as loc, _reaching(args.url):
        points = track_file(
            loc,
            args.file,
            sensor=args.sensor,
            every_ms=every,
            sequence=sequence,
            window_ms=args.window_ms,
            windows_ms=args.windows_ms,
            session=args.session,
            top_k=args.top_k,
            rerank=args.rerank,
            sequence_method=args.sequence_method,
            fix_threshold=args.fix_threshold,
        )
    if not points:
        raise EvprError(f"{args.file}: no window with events every {every:g} ms")
    csv_path = write_csv(points, out.with_name(out.name + ".csv"))
    geo_path = write_geojson(points, out.with_name(out.name + ".geojson"))
    last = points[-1]
    fixes = sum(pt.fix for pt in points)
    print(
        f"{len(points)} estimates every {every:g} ms (sequences of up to {sequence}), {fixes} "
        f"of them fixes; last: lat {last.lat:.6f} lon {last.lon:.6f} "
        f"{'fix' if last.fix else 'no fix'} confidence {last.confidence:.2f}"
    )
    print(f"track: {csv_path}, {geo_path}")
    return 0
