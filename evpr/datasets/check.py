"""``evpr dataset check DIR``: find what is wrong with a dataset directory.

Checks (each problem is reported once per traverse and kind, with a count and examples):
dataset.json readable with name / sensor / traverses; every traverse directory, frames.csv and
events.h5 present and well formed; images named in frames.csv exist; sample and event
timestamps non-decreasing; events inside the sensor; every sample has events in its 25 ms
window (paper, Sec. III-A); lat / lon in range; split values in train / val / test; splits
geographically consistent across traverses (:func:`evpr.datasets.splits.inconsistent_samples`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from evpr.core.errors import DatasetError
from evpr.core.geo import latlon_of
from evpr.datasets.format import DEFAULT_WINDOW_US, SPLITS, Dataset, Sample
from evpr.datasets.splits import inconsistent_samples

log = logging.getLogger(__name__)


@dataclass
class CheckReport:
    """The outcome of :func:`check`: ``problems`` is empty when the dataset is sound."""

    root: Path
    problems: list[str] = field(default_factory=list)
    n_samples: int = 0
    n_events: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(
        self, traverse: str | None, what: str, examples: list = (), count: int | None = None
    ) -> None:
        where = f"{traverse}: " if traverse else ""
        n = len(examples) if count is None else count
        ex = ", ".join(str(e) for e in list(examples)[:3])
        more = f" (e.g. {ex}{', ...' if n > 3 else ''})" if ex else ""
        self.problems.append(f"{where}{what}{f' [{n}]' if n > 1 else ''}{more}")


def _check_samples(rep: CheckReport, trav: str, samples: list[Sample]) -> None:
    if not samples:
        rep.add(trav, "frames.csv has no samples")
        return
    t = np.array([s.t_us for s in samples], dtype=np.int64)
    bad = np.flatnonzero(np.diff(t) < 0) + 1
    if bad.size:
        rep.add(
            trav,
            "sample timestamps unsorted in frames.csv",
            [f"row {i}: {t[i - 1]} -> {t[i]} us" for i in bad],
        )
    oob = [
        s
        for s in samples
        if not (-90 <= s.lat <= 90 and -180 <= s.lon <= 180) or np.isnan(s.lat + s.lon)
    ]
    if oob:
        rep.add(trav, "lat/lon out of range", [f"row {s.index}: ({s.lat}, {s.lon})" for s in oob])
    wrong = [s for s in samples if s.split not in SPLITS]
    if wrong:
        rep.add(
            trav,
            f"split not one of {'/'.join(SPLITS)}",
            [f"row {s.index}: {s.split!r}" for s in wrong],
        )
    for kind in ("rgb", "aps"):
        paths = [(s.index, getattr(s, kind)) for s in samples]
        missing = [
            f"row {i}: {p}"
            for i, p in paths
            if p is not None and not (p.is_file() and p.stat().st_size)
        ]
        if missing:
            rep.add(trav, f"missing {kind} images", missing)


def _check_events(
    rep: CheckReport, ds: Dataset, trav: str, samples: list[Sample], window_us: int
) -> None:
    path = ds.root / trav / "events.h5"
    if not path.is_file():
        rep.add(trav, f"missing {path}")
        return
    w, h = ds.sensor
    try:
        ar = ds.events(trav)
        n = len(ar)
        rep.n_events += n
        last, unsorted, n_unsorted, outside = None, [], 0, 0
        chunk = 1 << 22
        for lo, ev in tqdm(
            zip(range(0, n, chunk), ar.iter_chunks(chunk), strict=True),
            total=-(-n // chunk),
            desc=f"check {trav} events",
            unit="chunk",
            disable=n < 4 * chunk,
        ):
            t = ev["t"]
            if last is not None and len(t) and t[0] < last:
                unsorted.append(f"index {lo}: {last} -> {t[0]} us")
                n_unsorted += 1
            dec = np.flatnonzero(np.diff(t) < 0)
            unsorted.extend(f"index {lo + i + 1}: {t[i]} -> {t[i + 1]} us" for i in dec[:3])
            n_unsorted += int(dec.size)
            outside += int(np.count_nonzero((ev["x"] >= w) | (ev["y"] >= h)))
            last = int(t[-1]) if len(t) else last
    except DatasetError as exc:
        rep.add(trav, str(exc))
        return
    if n_unsorted:
        rep.add(trav, "event timestamps unsorted in events.h5", unsorted, count=n_unsorted)
    if outside:
        rep.add(trav, f"events outside the {w}x{h} sensor", count=outside)
    if not samples or n_unsorted:
        return  # windows cannot be counted by binary search on an unsorted stream
    t_s = np.array([s.t_us for s in samples], dtype=np.int64)
    counts = ar.count_windows(t_s, window_us)
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        rep.add(
            trav,
            f"samples with no events in their {window_us / 1000:g} ms window",
            [f"row {i} (t={t_s[i]} us)" for i in empty],
        )


def check(
    root: str | os.PathLike, window_us: int | None = None, radius_m: float = 20.0
) -> CheckReport:
    """Check a dataset directory; never raises for a bad dataset (problems are reported).

    Args:
        root: dataset directory.
        window_us: event window of a sample (default: dataset.json ``window_us`` or 25 ms).
        radius_m: neighbourhood for the split-consistency test.
    """
    rep = CheckReport(Path(root))
    try:
        ds = Dataset.open(root)
    except DatasetError as exc:
        rep.problems.append(str(exc))
        return rep
    rep.root = ds.root
    window_us = int(window_us or ds.meta.get("window_us") or DEFAULT_WINDOW_US)
    if not ds.traverses:
        rep.add(None, "dataset.json lists no traverses")
    positions, labels, rows = {}, {}, {}
    for trav in ds.traverses:
        if not (ds.root / trav).is_dir():
            rep.add(trav, f"traverse directory {ds.root / trav} missing")
            continue
        try:
            samples = ds.samples(trav)
        except DatasetError as exc:
            rep.add(trav, str(exc))
            samples = []
        else:
            _check_samples(rep, trav, samples)
        rep.n_samples += len(samples)
        _check_events(rep, ds, trav, samples, window_us)
        good = [s for s in samples if -90 <= s.lat <= 90 and -180 <= s.lon <= 180]
        positions[trav] = latlon_of(good)
        labels[trav] = [s.split for s in good]
        rows[trav] = [s.index for s in good]
    flagged = inconsistent_samples(positions, labels, radius_m)
    by_trav: dict[str, list] = {}
    for trav, i, split, other in flagged:
        by_trav.setdefault(trav, []).append(f"row {rows[trav][i]}: {split}, neighbours {other}")
    for trav, ex in by_trav.items():
        rep.add(
            trav,
            f"splits not geographically consistent: samples whose every neighbour within "
            f"{radius_m:g} m in other traverses is in another split",
            ex,
        )
    return rep


def main(dataset: str | os.PathLike, window_us: int | None = None) -> Path:
    """Check ``dataset``; raises :class:`DatasetError` listing every problem, else returns its root."""
    rep = check(dataset, window_us)
    if not rep.ok:
        raise DatasetError(
            f"{rep.root}: {len(rep.problems)} problem(s):\n  " + "\n  ".join(rep.problems)
        )
    return rep.root
