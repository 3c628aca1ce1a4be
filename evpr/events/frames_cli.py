"""``evpr events frames``: render a recording's event frames as PNG files to look at.

Frames end at ``t_end_k = t_first - 1 + window + k * every`` (so the first window holds the
first event), for every ``t_end_k <= t_last`` (a recording shorter than one window gives one
frame, ending at its last event). Each is :func:`evpr.events.frame.event_frame` of the window
``(t_end_k - window, t_end_k]``, after the optional hot-pixel filter and the optional mapping
onto a model grid. Windows with no events, or none left after denoising, are skipped (and
counted). The file is read window by window (``evpr.events.readers.iter_windows``), never whole.

Output: ``DIR/frame_<k:06d>_t<t_end_us>.png`` (uint8 grey, 0 on edges) and ``DIR/frames.json``
(parameters, frame list), written last; a directory already rendered with the same parameters
is left alone, one rendered differently needs ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.atomic import atomic_write_bytes, atomic_write_json
from evpr.core.errors import EmptyWindowError, EvprError
from evpr.events.frame import FORMULATIONS, FrameConfig, event_frame
from evpr.events.types import EVENT_DTYPE, EventStream, parse_sensor

log = logging.getLogger(__name__)

MANIFEST = "frames.json"


def iter_frames(
    windows: Iterable[EventStream],
    config: FrameConfig = FrameConfig(),
    every_us: int | None = None,
    grid: tuple[int, int] | None = None,
    hot: np.ndarray | None = None,
    stats: dict[str, int] | None = None,
) -> Iterator[tuple[int, int, np.ndarray]]:
    """Event frames of a stream given as consecutive chunks (of any lengths, in time order).

    Args:
        windows: consecutive :class:`EventStream` chunks of one recording.
        config: frame parameters; ``config.window_us`` is the window length.
        every_us: time between frame ends, microseconds; None = the window length.
        grid: ``(width, height)`` to map the events onto first; None = the sensor's own.
        hot: (K, 2) ``(x, y)`` sensor pixels whose events are dropped first; None = none.
        stats: if given, receives ``{"events", "empty"}`` counts as frames are produced.

    Yields:
        ``(k, t_end_us, frame uint8 (H, W))`` for each frame of the schedule (see the module
        docstring) that is not empty.
    """
    from evpr.events.geometry import map_to_grid
    from evpr.events.hotpixels import drop_pixels

    window = config.window_us
    every = int(every_us or window)
    if every <= 0:
        raise EvprError(f"the frame interval must be positive, got {every} us")
    stats = stats if stats is not None else {}
    stats.setdefault("events", 0)
    stats.setdefault("empty", 0)
    buf = np.empty(0, dtype=EVENT_DTYPE)
    size: tuple[int, int] | None = None
    k, t_end, t_last = 0, None, None

    def frame_at(t: int) -> np.ndarray | None:
        try:
            return event_frame(buf, size[0], size[1], config, t_end_us=t)
        except EmptyWindowError as exc:
            stats["empty"] += 1
            log.debug("frame %d (t_end %d us) skipped: %s", k, t, exc)
            return None

    for stream in windows:
        ev = stream.events
        stats["events"] += len(ev)
        if hot is not None and len(hot):
            ev = drop_pixels(ev, stream.width, stream.height, hot)
        if grid is not None:
            ev = map_to_grid(ev, stream.width, stream.height, *grid)
        size = grid or (stream.width, stream.height)
        if ev.size == 0:
            continue
        if t_end is None:
            t_end = int(ev["t"][0]) - 1 + window
        t_last = int(ev["t"][-1])
        buf = np.concatenate([buf, ev]) if buf.size else ev
        while t_last > t_end:  # every event up to t_end has arrived
            frame = frame_at(t_end)
            if frame is not None:
                yield k, t_end, frame
            k, t_end = k + 1, t_end + every
            buf = buf[np.searchsorted(buf["t"], t_end - window, side="right") :]
    if t_end is None or t_last is None:
        return
    while t_end <= t_last:
        frame = frame_at(t_end)
        if frame is not None:
            yield k, t_end, frame
        k, t_end = k + 1, t_end + every
    if k == 0:  # shorter than one window: one frame, at the last event
        frame = frame_at(t_last)
        if frame is not None:
            yield 0, t_last, frame


def _recording_hot_pixels(path: Path, sensor: Any) -> np.ndarray | None:
    """Hot pixels (K, 2) of ``(x, y)`` over the whole recording (one streaming pass)."""
    from evpr.events import readers
    from evpr.events.hotpixels import hot_pixel_mask, pixel_counts

    counts = None
    for stream in readers.iter_windows(path, 1_000_000, sensor=sensor):
        c = pixel_counts(stream.events, stream.width, stream.height)
        counts = c if counts is None else counts + c
    if counts is None:
        return None
    ys, xs = np.nonzero(hot_pixel_mask(counts))
    log.info("%s: %d hot pixels (their events are dropped)", path, len(xs))
    return np.stack([xs, ys], axis=1)


def main(
    path: str | Path,
    out: str | Path,
    window_ms: float = 25.0,
    every_ms: float | None = None,
    sensor: str | tuple[int, int] | None = None,
    grid: str | tuple[int, int] | None = None,
    formulation: str = "exponential",
    n_denoise: int = 1,
    n_fill: int = 4,
    hot_pixels: bool = False,
    max_frames: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Render the event frames of the recording ``path`` into ``out`` as PNG files.

    Args:
        path: an event file any reader of :mod:`evpr.events.readers` understands.
        out: output directory (created).
        window_ms: window length in milliseconds (the paper: 25).
        every_ms: time between frame ends in milliseconds; None = ``window_ms``.
        sensor: ``"WxH"`` for files that do not say their geometry.
        grid: ``"WxH"`` model grid to map events onto (scale to cover, centre-crop); None keeps
            the sensor's.
        formulation, n_denoise, n_fill: :class:`FrameConfig` parameters.
        hot_pixels: find hot pixels over the whole recording first and drop their events.
        max_frames: stop after this many frames.
        overwrite: replace a directory rendered with other parameters.

    Returns:
        ``out``.
    """
    import cv2
    from tqdm import tqdm

    from evpr.events import readers

    path, out = Path(path), Path(out)
    if not path.is_file():
        raise EvprError(f"{path}: no such file")
    config = FrameConfig(
        window_us=int(round(float(window_ms) * 1000)),
        formulation=formulation,
        n_denoise=int(n_denoise),
        n_fill=int(n_fill),
    )
    every_us = int(round(float(every_ms) * 1000)) if every_ms is not None else None
    if every_us is not None and every_us <= 0:
        raise EvprError(f"--every-ms must be positive, got {every_ms}")
    if max_frames is not None and max_frames < 1:
        raise EvprError(f"--max-frames must be at least 1, got {max_frames}")
    grid_wh = parse_sensor(grid, "grid") if isinstance(grid, str) else grid
    params: dict[str, Any] = {
        "source": str(path.resolve()),
        "frame": config.to_dict(),
        "every_us": every_us or config.window_us,
        "grid": list(grid_wh) if grid_wh else None,
        "hot_pixels": bool(hot_pixels),
        "max_frames": max_frames,
    }
    manifest = out / MANIFEST
    if manifest.is_file() and not overwrite:
        old = json.loads(manifest.read_text())
        if old.get("params") == params:
            log.info("%s: already rendered with these parameters", out)
            return out
        raise EvprError(f"{out} holds frames rendered with other parameters; pass --overwrite")
    existing = sorted(out.glob("frame_*.png")) if out.is_dir() else []
    if existing and not overwrite:
        raise EvprError(f"{out} already holds {len(existing)} frame PNGs; pass --overwrite")
    for old_file in [*existing, manifest]:
        old_file.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)

    hot = _recording_hot_pixels(path, sensor) if hot_pixels else None

    stats: dict[str, int] = {}
    frames: list[dict[str, Any]] = []
    windows = readers.iter_windows(path, config.window_us, sensor=sensor)
    gen = iter_frames(windows, config, every_us, grid_wh, hot, stats)
    for k, t_end, frame in tqdm(gen, desc=f"frames {path.name}", unit="frame", disable=None):
        ok, png = cv2.imencode(".png", frame)
        if not ok:  # pragma: no cover - OpenCV failure
            raise EvprError(f"could not encode frame {k} as PNG")
        name = f"frame_{k:06d}_t{t_end}.png"
        atomic_write_bytes(out / name, png.tobytes())
        frames.append({"file": name, "index": k, "t_end_us": t_end})
        if max_frames is not None and len(frames) >= max_frames:
            gen.close()
            break
    if not frames:
        raise EmptyWindowError(f"{path}: no frame could be built ({stats.get('events', 0)} events)")
    doc = {
        "params": params,
        "events_read": stats.get("events", 0),
        "skipped_empty": stats.get("empty", 0),
        "hot_pixels": [] if hot is None else hot.tolist(),
        "frames": frames,
    }
    atomic_write_json(manifest, doc, indent=1)
    log.info(
        "%s: %d frames written to %s (%d empty windows skipped)",
        path,
        len(frames),
        out,
        stats.get("empty", 0),
    )
    return out


def _handler(args: argparse.Namespace) -> int:
    out = main(
        args.file,
        args.out,
        window_ms=args.window_ms,
        every_ms=args.every_ms,
        sensor=args.sensor,
        grid=args.grid,
        formulation=args.formulation,
        n_denoise=args.n_denoise,
        n_fill=args.n_fill,
        hot_pixels=args.hot_pixels,
        max_frames=args.max_frames,
        overwrite=args.overwrite,
    )
    n = len(json.loads((out / MANIFEST).read_text())["frames"])
    print(f"{n} frames in {out}")
    return 0


def add_frames_parser(events_subparsers: Any) -> argparse.ArgumentParser:
    """Add ``frames`` to the ``evpr events`` subcommands; returns its parser."""
    p = events_subparsers.add_parser(
        "frames",
        help="render a recording's event frames as PNG files",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("file", type=Path, help="event file (any format evpr reads)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--window-ms", type=float, default=25.0, help="window length (default 25)")
    p.add_argument(
        "--every-ms", type=float, default=None, help="time between frames (default: window)"
    )
    p.add_argument("--sensor", default=None, metavar="WxH", help="geometry, if the file has none")
    p.add_argument(
        "--grid", default=None, metavar="WxH", help="map events onto this model grid first"
    )
    p.add_argument("--formulation", choices=FORMULATIONS, default="exponential")
    p.add_argument("--n-denoise", type=int, default=1, help="N_d (default 1; 0 disables)")
    p.add_argument("--n-fill", type=int, default=4, help="N_f (default 4; 5 disables)")
    p.add_argument(
        "--hot-pixels", action="store_true", help="drop hot pixels (docs/event-frame.md)"
    )
    p.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--overwrite", action="store_true", help="replace frames rendered otherwise")
    p.set_defaults(func=_handler)
    return p
