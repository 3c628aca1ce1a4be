"""Brisbane-Event-VPR importer: ROS1 bags (no ROS install), NMEA GPS, consumer videos -> our format.

Brisbane-Event-VPR (Fischer & Milford, RA-L 2020) drives one ~8 km route in six conditions
(Ji et al., Sec. IV-A). Per traverse:

- events: ``/dvs/events`` (``dvs_msgs/EventArray``) of ``dvs_vpr_<date>.bag``, streamed with
  :func:`evpr.events.readers.iter_windows`, or the parquet release (``t`` uint64 absolute us);
- APS frames: ``/dvs/image_raw`` (``sensor_msgs/Image``), dropping frames that are not 346 x 260
  and messages with ``header.stamp.secs < 100``; a sample takes the nearest frame in time;
- GPS: NMEA (:mod:`evpr.datasets.nmea`); ``ROS time = GPS time + video_beginning``;
- consumer frames: read from the video at ``t - video_beginning`` (OpenCV) and resized to the
  DAVIS resolution as the paper does ("we resize all the images with higher resolution to be
  consistent with event frames and DAVIS RGB images", Sec. IV-A);
- samples every ``spacing_m`` along the GPS track, split along the route with Table I's fractions.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from evpr.core.errors import DatasetError
from evpr.core.geo import cumulative_m
from evpr.datasets.brisbane_frames import (
    SENSOR,
    iter_aps_frames,
    nearest_frames,
    video_frames,
)
from evpr.datasets.format import DEFAULT_WINDOW_US
from evpr.datasets.nmea import read_nmea
from evpr.datasets.splits import TABLE_I_FRACTIONS, assign_splits
from evpr.datasets.writer import DatasetWriter, TraverseWriter

log = logging.getLogger(__name__)

EVENTS_TOPIC = "/dvs/events"
DEFAULT_SPACING_M = 1.2  # ~8 km / ~6.6k samples per traverse in Table I
STREAM_WINDOW_US = 200_000  # events are streamed this much recording at a time (bounds memory)
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".MP4", ".AVI", ".MOV")


@dataclass(frozen=True)
class BrisbaneTraverse:
    name: str
    bag: str  # bag / parquet stem
    stem: str  # NMEA / video stem
    video_beginning: float  # ROS time (s) of the first consumer-video frame


TRAVERSES = {
    t.name: t
    for t in (
        BrisbaneTraverse(
            "sunset1", "dvs_vpr_2020-04-21-17-03-03", "20200421_170039-sunset1", 1587452582.35
        ),
        BrisbaneTraverse(
            "sunset2", "dvs_vpr_2020-04-22-17-24-21", "20200422_172431-sunset2", 1587540271.65
        ),
        BrisbaneTraverse(
            "daytime", "dvs_vpr_2020-04-24-15-12-03", "20200424_151015-daytime", 1587705130.80
        ),
        BrisbaneTraverse(
            "night", "dvs_vpr_2020-04-27-18-13-29", "20200427_181204-night", 1587975221.10
        ),
        BrisbaneTraverse(
            "morning", "dvs_vpr_2020-04-28-09-14-11", "20200428_091154-morning", 1588029265.73
        ),
        BrisbaneTraverse(
            "sunrise", "dvs_vpr_2020-04-29-06-20-23", "20200429_061912-sunrise", 1588105232.91
        ),
    )
}


def _find(directory: Path | None, stem: str, exts: Iterable[str]) -> Path | None:
    if directory is None:
        return None
    if not directory.is_dir():
        raise DatasetError(f"{directory}: no such directory")
    hits = sorted(p for p in directory.glob(f"{stem}*") if p.suffix in tuple(exts) and p.is_file())
    if len(hits) > 1:
        log.warning("several files match %s in %s; using %s", stem, directory, hits[0].name)
    return hits[0] if hits else None


def plan_samples(
    fixes: np.ndarray, video_beginning_s: float, spacing_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sample times and positions every ``spacing_m`` along the GPS track.

    Args:
        fixes: (N, 3) from :func:`read_nmea`: GPS seconds, lat, lon.
        video_beginning_s: ROS time (s) of GPS time 0.
        spacing_m: distance between samples along the track, metres.

    Returns:
        ``t_us`` int64 (S,) ROS times in microseconds and ``latlon`` float64 (S, 2), linearly
        interpolated between the fixes.
    """
    if spacing_m <= 0:
        raise DatasetError(f"sample spacing must be > 0 m, got {spacing_m}")
    cum = cumulative_m(fixes[:, 1:3])
    targets = np.arange(0.0, cum[-1] + 1e-9, spacing_m)
    t_s = np.interp(targets, cum, fixes[:, 0])
    latlon = np.stack(
        [np.interp(targets, cum, fixes[:, 1]), np.interp(targets, cum, fixes[:, 2])], -1
    )
    t_us = np.round((video_beginning_s + t_s) * 1e6).astype(np.int64)
    return t_us, latlon


def _duration_s(source: Path) -> int | None:
    """Seconds of recording in a bag or parquet file, for the progress bar (None if unknown)."""
    try:
        if source.suffix == ".parquet":
            import pyarrow.parquet as pq

            meta = pq.ParquetFile(source).metadata
            col = meta.schema.names.index("t")
            first, last = (
                meta.row_group(0).column(col),
                meta.row_group(meta.num_row_groups - 1).column(col),
            )
            return int(np.ceil((last.statistics.max - first.statistics.min) / 1e6))
        from rosbags.rosbag1 import Reader

        with Reader(source) as reader:
            return int(np.ceil(reader.duration / 1e9))
    except Exception:  # only a progress bar: never fail the import for it
        return None


def _stream_events(
    source: Path, tw: TraverseWriter, t_samples: np.ndarray, desc: str
) -> np.ndarray:
    """Stream ``source`` (bag or parquet) into ``tw``, :data:`STREAM_WINDOW_US` at a time.

    Returns:
        int64 (S,): the number of events in each sample's 25 ms window ``(t - 25 ms, t]``.
    """
    from evpr.events.readers import iter_windows

    counts = np.zeros(len(t_samples), np.int64)
    lo_edge = t_samples - DEFAULT_WINDOW_US
    t0 = None
    span = _duration_s(source)
    with tqdm(total=span, unit="s", desc=desc, leave=False) as bar:  # seconds of recording
        for win in iter_windows(source, STREAM_WINDOW_US, sensor=SENSOR, topic=EVENTS_TOPIC):
            t = win.events["t"]
            if not len(t):
                continue
            tw.append_events(win.events)
            # only samples whose window can meet this chunk: t_s >= t[0] and t_s - 25 ms < t[-1]
            j0, j1 = (
                np.searchsorted(t_samples, t[0], "left"),
                np.searchsorted(lo_edge, t[-1], "left"),
            )
            if j1 > j0:
                ts, lo = t_samples[j0:j1], lo_edge[j0:j1]
                counts[j0:j1] += np.searchsorted(t, ts, "right") - np.searchsorted(t, lo, "right")
            t0 = int(t[0]) if t0 is None else t0
            done = int((int(t[-1]) - t0) // 1_000_000)
            if span and done > bar.n:
                bar.update(min(done, span) - bar.n)
    return counts


def main(
    bags: str | os.PathLike | None,
    nmea: str | os.PathLike,
    out: str | os.PathLike,
    videos: str | os.PathLike | None = None,
    parquet: str | os.PathLike | None = None,
    traverses: list[str] | None = None,
    spacing_m: float | None = None,
    video_beginning: Mapping[str, float] | None = None,
    rgb_size: tuple[int, int] | None = SENSOR,
    split_gap_m: float = 0.0,
    fractions: Mapping[str, float] = TABLE_I_FRACTIONS,
    overwrite: bool = False,
) -> Path:
    """Convert Brisbane-Event-VPR into a dataset at ``out``; returns ``out``.

    Args:
        bags, nmea, videos, parquet: directories of the release's files (see the module doc).
        traverses: names to import (default: every traverse whose events and NMEA are found).
        spacing_m: sample spacing along the route (default :data:`DEFAULT_SPACING_M`).
        video_beginning: per-traverse overrides of :data:`TRAVERSES` offsets (ROS seconds).
        rgb_size: consumer frames resized to (width, height); None keeps them native.
        split_gap_m: metres of route left out between two splits.
        overwrite: rebuild ``out`` if it exists (otherwise an existing dataset is kept).
    """
    out = Path(out)
    if (out / "dataset.json").is_file() and not overwrite:
        log.info("%s exists; skipping (pass overwrite=True to rebuild)", out)
        return out
    dirs = {
        k: Path(v) if v is not None else None
        for k, v in (("bags", bags), ("nmea", nmea), ("videos", videos), ("parquet", parquet))
    }
    offsets = _offsets(video_beginning)
    wanted = traverses or list(TRAVERSES)
    spacing = _check_options(wanted, spacing_m, split_gap_m, rgb_size)
    plans = {}
    for name in wanted:
        plan = _plan(name, dirs, offsets[name], spacing, asked=bool(traverses))
        if plan is not None:
            plans[name] = plan
    if not plans:
        raise DatasetError(
            f"no Brisbane traverse found (bags {dirs['bags']}, parquet {dirs['parquet']}, nmea {dirs['nmea']})"
        )
    provenance = {
        "source": "Brisbane-Event-VPR",
        "synthetic": False,
        "tool": "evpr dataset import-brisbane",
        "spacing_m": spacing,
        "video_beginning": {n: offsets[n] for n in plans},
        "files": {
            n: {k: (p[k].name if p[k] else None) for k in ("events", "bag", "nmea", "video")}
            for n, p in plans.items()
        },
    }
    split_meta = {"method": "along-route", "fractions": dict(fractions), "gap_m": split_gap_m}
    with DatasetWriter(
        out, "brisbane-event-vpr", SENSOR, rgb_size, provenance, split=split_meta,
        overwrite=overwrite,
    ) as w:  # fmt: skip
        for name, p in plans.items():
            _write_events(w.traverse(name), name, p, offsets[name])
        ref = "daytime" if "daytime" in plans else next(iter(plans))
        split_meta["reference"] = ref
        labels = assign_splits(
            {n: p["latlon"] for n, p in plans.items()}, ref, fractions, gap_m=split_gap_m
        )
        for name, p in plans.items():
            _write_samples(w.traverse(name), name, p, labels[name], offsets[name], rgb_size)
    return out


def _offsets(video_beginning: Mapping[str, float] | None) -> dict[str, float]:
    """Each traverse's ``video_beginning`` (ROS s): :data:`TRAVERSES`' with the overrides."""
    offsets = {n: t.video_beginning for n, t in TRAVERSES.items()}
    for name, value in (video_beginning or {}).items():
        if name not in TRAVERSES:
            raise DatasetError(
                f"unknown Brisbane traverse {name!r} (known: {', '.join(TRAVERSES)})"
            )
        offsets[name] = float(value)
    return offsets


def _check_options(
    wanted: list[str],
    spacing_m: float | None,
    split_gap_m: float,
    rgb_size: tuple[int, int] | None,
) -> float:
    """Checks :func:`main`'s options; returns the sample spacing (m)."""
    unknown = [n for n in wanted if n not in TRAVERSES]
    if unknown:
        raise DatasetError(
            f"unknown Brisbane traverse(s) {unknown} (known: {', '.join(TRAVERSES)})"
        )
    spacing = float(DEFAULT_SPACING_M if spacing_m is None else spacing_m)
    if not spacing > 0:
        raise DatasetError(f"--spacing-m must be > 0, got {spacing_m}")
    if not split_gap_m >= 0:
        raise DatasetError(f"--split-gap-m must be >= 0, got {split_gap_m}")
    if rgb_size is not None and (len(rgb_size) != 2 or min(int(v) for v in rgb_size) < 1):
        raise DatasetError(f"--rgb-size must be WxH with both >= 1, got {rgb_size}")
    return spacing


def _plan(
    name: str, dirs: dict[str, Path | None], offset: float, spacing: float, asked: bool
) -> dict | None:
    """Traverse ``name``'s files and planned samples (``t_us`` (N,) ROS us, ``latlon`` (N, 2)
    degrees, every ``spacing`` m); None when its events or NMEA are missing and it was not
    ``asked`` for by name (then an error)."""
    tr = TRAVERSES[name]
    src = _find(dirs["parquet"], tr.bag, (".parquet",)) or _find(dirs["bags"], tr.bag, (".bag",))
    gps = _find(dirs["nmea"], tr.stem, (".nmea", ".txt", ".log"))
    if src is None or gps is None:
        what = f"events {tr.bag}*" if src is None else f"NMEA {tr.stem}*"
        if asked:  # asked for by name: an error
            raise DatasetError(f"{name}: {what} not found")
        log.info("%s: no %s; skipped", name, what)
        return None
    bag = _find(dirs["bags"], tr.bag, (".bag",))
    video = _find(dirs["videos"], tr.stem, VIDEO_EXTS)
    if dirs["videos"] is not None and video is None:
        log.warning(
            "%s: no video %s* in %s; samples get no rgb image", name, tr.stem, dirs["videos"]
        )
    t_us, latlon = plan_samples(read_nmea(gps), offset, spacing)
    return {"events": src, "bag": bag, "nmea": gps, "video": video, "t_us": t_us, "latlon": latlon}


def _write_events(tw: TraverseWriter, name: str, p: dict, offset: float) -> None:
    """Stream the plan ``p``'s events into ``tw``; keep (in ``p``) the samples that have events
    and that the video covers, if there is one."""
    counts = _stream_events(p["events"], tw, p["t_us"], f"{name} events")
    keep = counts > 0
    if p["video"] is not None:  # only times the video covers
        cap = cv2.VideoCapture(str(p["video"]))
        n_frames, fps = cap.get(cv2.CAP_PROP_FRAME_COUNT), cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        rel = p["t_us"] / 1e6 - offset
        keep &= (rel >= 0) & ((rel < n_frames / fps) if n_frames > 0 and fps > 0 else True)
    log.info("%s: %d of %d planned samples kept", name, int(keep.sum()), len(keep))
    p["t_us"], p["latlon"] = p["t_us"][keep], p["latlon"][keep]


def _write_samples(
    tw: TraverseWriter,
    name: str,
    p: dict,
    lab: np.ndarray,
    offset: float,
    rgb_size: tuple[int, int] | None,
) -> None:
    """The samples of plan ``p`` that have a split label ``lab`` (and a video frame when there
    is a video), with their nearest APS frame and their consumer frame."""
    t_us = p["t_us"]
    aps = nearest_frames(t_us, iter_aps_frames(p["bag"])) if p["bag"] else iter([None] * len(t_us))
    rgb = (
        video_frames(p["video"], t_us / 1e6 - offset, rgb_size)
        if p["video"]
        else iter([None] * len(t_us))
    )
    pairs = zip(aps, rgb, strict=True)
    for i, (a, r) in enumerate(tqdm(pairs, total=len(t_us), desc=f"{name} images", leave=False)):
        if lab[i] and not (p["video"] is not None and r is None):
            tw.add_sample(int(t_us[i]), *map(float, p["latlon"][i]), r, a, str(lab[i]))
