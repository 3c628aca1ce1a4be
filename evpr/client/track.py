"""Stream a whole recording through the service in one session: the robot's track.

``Localizer.track(stream, every_ms=100, sequence=10)`` sends the window ending every
``every_ms`` of the recording, in time order, in one session, and returns one
:class:`TrackPoint` per answered window; :func:`write_csv` and :func:`write_geojson` save it.
"""

from __future__ import annotations

import csv
import os
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from evpr.client.errors import LocalizerError
from evpr.core.atomic import atomic_write_json, atomic_write_text
from evpr.core.errors import EvprError
from evpr.events.types import EventStream


class LocalizerLike(Protocol):
    """What a track needs of a client: :meth:`evpr.client.Localizer.localize` (this module
    does not import the client class, which imports it for ``Localizer.track``)."""

    def localize(self, events: EventStream | np.ndarray, sensor=None, **options: Any) -> Any: ...


@dataclass(frozen=True)
class TrackPoint:
    """One answered window.

    Attributes:
        t_us: the window's end, microseconds (the recording's clock).
        lat, lon, confidence: the sequence estimate (degrees; belief within 35 m, 0..1).
        length: queries it rests on.
        top_id, top_lat, top_lon: the sequence's best database image.
        single_lat, single_lon, single_confidence: this window's own (single-burst) estimate.
        events: events in the window.
        p_correct, fix: the sequence estimate's calibrated probability of lying within 35 m
            (empty: uncalibrated models) and whether it is a fix (docs/confidence.md).
        single_p_correct, single_fix: the same of the window's own estimate.
    """

    t_us: int
    lat: float
    lon: float
    confidence: float
    length: int
    top_id: str
    top_lat: float
    top_lon: float
    single_lat: float
    single_lon: float
    single_confidence: float
    events: int
    p_correct: float | None = None
    fix: bool = True
    single_p_correct: float | None = None
    single_fix: bool = True


def window_ends(stream: EventStream, every_ms: float, longest_ms: float) -> np.ndarray:
    """Window ends every ``every_ms`` from the first full window to the last event (int64 us)."""
    if not every_ms > 0:
        raise EvprError(f"every_ms must be positive, got {every_ms}")
    if len(stream) == 0:
        raise EvprError("the recording has no events")
    t0 = int(stream.events["t"][0]) + int(round(longest_ms * 1000))
    t1 = int(stream.t_last_us)
    step = max(1, int(round(every_ms * 1000)))
    return np.arange(min(t0, t1), t1 + 1, step, dtype=np.int64)


def track(
    loc: LocalizerLike,
    stream: EventStream,
    *,
    every_ms: float = 100.0,
    sequence: int = 10,
    window_ms: float = 25.0,
    windows_ms: Sequence[float] | None = None,
    session: str | None = None,
    progress: bool = True,
    **options: Any,
) -> list[TrackPoint]:
    """Localise every ``every_ms`` of ``stream`` in one session (see the module docstring).

    Windows without events are skipped (no point). ``session`` defaults to a fresh random id;
    other ``options`` (``top_k``, ``rerank``, ``sequence_method``...) go to every request.
    """
    longest = max(windows_ms) if windows_ms else window_ms
    ends = window_ends(stream, every_ms, longest)
    span = int(round(longest * 1000))
    windows = ((int(t), stream.window(int(t) - span, int(t))) for t in ends)
    return track_windows(
        loc, windows, sequence=sequence, window_ms=window_ms, windows_ms=windows_ms,
        session=session, progress=progress, total=len(ends), **options,
    )  # fmt: skip


def track_file(
    loc: LocalizerLike,
    path: str | os.PathLike,
    *,
    every_ms: float = 100.0,
    sensor: tuple[int, int] | str | None = None,
    window_ms: float = 25.0,
    windows_ms: Sequence[float] | None = None,
    **kw: Any,
) -> list[TrackPoint]:
    """:func:`track` over a recording file, streamed: memory holds one chunk of the file plus a
    window, whatever its size (:func:`evpr.events.readers.iter_sliding_windows`)."""
    from evpr.events.readers import iter_sliding_windows

    if not every_ms > 0:
        raise EvprError(f"every_ms must be positive, got {every_ms}")
    longest = max(windows_ms) if windows_ms else window_ms
    windows = iter_sliding_windows(
        path, int(round(every_ms * 1000)), int(round(longest * 1000)), sensor
    )
    return track_windows(loc, windows, window_ms=window_ms, windows_ms=windows_ms, **kw)


def track_windows(
    loc: LocalizerLike,
    windows: Iterable[tuple[int, EventStream]],
    *,
    sequence: int = 10,
    window_ms: float = 25.0,
    windows_ms: Sequence[float] | None = None,
    session: str | None = None,
    progress: bool = True,
    total: int | None = None,
    **options: Any,
) -> list[TrackPoint]:
    """The requests of a track: ``windows`` are ``(t_end_us, events)`` in time order."""
    from tqdm import tqdm

    session = session or f"track-{uuid.uuid4().hex[:12]}"
    points: list[TrackPoint] = []
    for t, win in tqdm(windows, desc="localize", unit="window", total=total, disable=not progress):
        t = int(t)
        if len(win) == 0:
            continue
        try:
            res = loc.localize(
                win,
                t_end_us=t,
                window_ms=None if windows_ms else window_ms,
                windows_ms=list(windows_ms) if windows_ms else None,
                session=session,
                sequence=sequence,
                **options,
            )
        except LocalizerError as exc:
            if exc.status == 422 and "no usable events" in exc.detail:
                continue  # every event filtered out (e.g. hot pixels only): no point
            raise
        seq = res.sequence
        if seq is None:
            raise EvprError("the service answered without a sequence block (too old a service?)")
        top = seq.matches[0]
        points.append(
            TrackPoint(
                t_us=t,
                lat=seq.lat,
                lon=seq.lon,
                confidence=seq.confidence,
                length=seq.length,
                top_id=top.id,
                top_lat=top.lat,
                top_lon=top.lon,
                single_lat=res.location.lat,
                single_lon=res.location.lon,
                single_confidence=res.location.confidence,
                events=int(res.window["events"]),
                p_correct=seq.p_correct,
                fix=seq.fix.fix,
                single_p_correct=res.location.p_correct,
                single_fix=res.fix.fix,
            )
        )
    return points


def write_csv(points: Sequence[TrackPoint], path: Path) -> Path:
    """One row per point, the :class:`TrackPoint` fields as columns (header first)."""
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = [f.name for f in fields(TrackPoint)]
    w.writerow(names)
    for p in points:
        d = asdict(p)
        w.writerow([d[n] for n in names])
    return atomic_write_text(path, buf.getvalue(), parents=True)


def write_geojson(points: Sequence[TrackPoint], path: Path) -> Path:
    """A FeatureCollection: the track as a LineString, and one Point per estimate (its
    properties: time, confidence, length, top match). Coordinates are ``[lon, lat]``."""
    feats: list[dict] = []
    if len(points) >= 2:
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": [[p.lon, p.lat] for p in points]},
                "properties": {"name": "track", "points": len(points)},
            }
        )
    for p in points:
        props = {k: v for k, v in asdict(p).items() if k not in ("lat", "lon")}
        feats.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [p.lon, p.lat]},
                "properties": props,
            }
        )
    doc = {"type": "FeatureCollection", "features": feats}
    return atomic_write_json(path, doc, parents=True)
