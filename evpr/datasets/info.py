"""``evpr dataset info DIR``: a summary table per traverse and split, and the chance level.

Per traverse and split: samples, events, duration and route length, where a split's events,
duration and length are summed over consecutive samples (rows i, i+1 of frames.csv) that are
both in that split, so that a split made of several stretches does not count the gaps.

Chance level of a split: the mean, over the split's query samples of every traverse, of the
fraction of the daytime database of the same split within 35 m (paper, Sec. IV-C) of the
query, i.e. the probability that a blind guess is right at Recall@1.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import DatasetError
from evpr.core.geo import MATCH_RADIUS_M, distance_m, latlon_of, pairwise_m
from evpr.datasets.format import SPLITS, Dataset


def _stats(
    t: np.ndarray, ll: np.ndarray, events_between: np.ndarray, mask: np.ndarray
) -> dict[str, Any]:
    """Statistics over rows in ``mask``; steps only between consecutive rows both in it."""
    pair = mask[:-1] & mask[1:] if len(mask) > 1 else np.zeros(0, bool)
    steps = distance_m(ll[:-1, 0], ll[:-1, 1], ll[1:, 0], ll[1:, 1]) if len(ll) > 1 else np.zeros(0)
    return {
        "samples": int(mask.sum()),
        "events": int(events_between[pair].sum()),
        "duration_s": float(np.diff(t)[pair].sum() / 1e6) if len(t) > 1 else 0.0,
        "length_m": float(np.asarray(steps)[pair].sum()) if len(t) > 1 else 0.0,
    }


def chance_level(
    query_latlon: np.ndarray,
    db_latlon: np.ndarray,
    radius_m: float = MATCH_RADIUS_M,
    chunk: int = 1024,
) -> float:
    """Mean fraction of the database within ``radius_m`` of a query (NaN if either is empty)."""
    q = np.asarray(query_latlon, dtype=np.float64).reshape(-1, 2)
    db = np.asarray(db_latlon, dtype=np.float64).reshape(-1, 2)
    if not len(q) or not len(db):
        return float("nan")
    hits = [
        (pairwise_m(q[i : i + chunk], db) <= radius_m).mean(axis=1) for i in range(0, len(q), chunk)
    ]
    return float(np.concatenate(hits).mean())


def chance_by_split(
    ds: Dataset, database: str = "daytime", radius_m: float = MATCH_RADIUS_M
) -> tuple[str | None, dict[str, float | None]]:
    """The database traverse (``database``, else the first one) and the chance level of each
    split: queries of every traverse against that split of the database (None: the database
    has no sample in the split)."""
    positions = {}
    for trav in ds.traverses:
        samples = ds.samples(trav)
        ll = latlon_of(samples)
        positions[trav] = (ll, np.array([s.split for s in samples]))
    db_name = database if database in positions else (ds.traverses[0] if ds.traverses else None)
    chance: dict[str, float | None] = {}
    for s in SPLITS:
        if db_name is None:
            break
        db_ll, db_split = positions[db_name]
        queries = [ll[sp == s] for ll, sp in positions.values()]
        q = np.concatenate(queries) if queries else np.zeros((0, 2))
        if len(q):
            c = chance_level(q, db_ll[db_split == s], radius_m)
            chance[s] = c if np.isfinite(c) else None  # None: no database sample in this split
    return db_name, chance


def info(
    root: str | os.PathLike, database: str = "daytime", radius_m: float = MATCH_RADIUS_M
) -> dict[str, Any]:
    """Summary of a dataset as a dict: ``rows`` (one per traverse and split, plus ``all``),
    ``chance`` (split -> chance level, with the database traverse), and dataset metadata."""
    ds = Dataset.open(root)
    rows = []
    for trav in ds.traverses:
        samples = ds.samples(trav)
        t = np.array([s.t_us for s in samples], dtype=np.int64)
        ll = latlon_of(samples)
        split = np.array([s.split for s in samples])
        try:
            ar = ds.events(trav)
            n_events = len(ar)
            idx = np.asarray(ar.searchsorted(t, "right")) if len(t) else np.zeros(0, np.int64)
        except DatasetError:
            n_events, idx = 0, np.zeros(len(t), np.int64)
        between = np.diff(idx)
        for s in SPLITS:
            if np.any(split == s):
                rows.append({"traverse": trav, "split": s, **_stats(t, ll, between, split == s)})
        total = _stats(t, ll, between, np.ones(len(t), bool))
        total["events"] = n_events
        rows.append({"traverse": trav, "split": "all", **total})
    db_name, chance = chance_by_split(ds, database, radius_m)
    return {
        "root": str(ds.root),
        "name": ds.name,
        "sensor": list(ds.sensor),
        "provenance": ds.meta.get("provenance", {}),
        "database": db_name,
        "radius_m": radius_m,
        "rows": rows,
        "chance": chance,
    }


def format_info(summary: dict[str, Any]) -> str:
    """The summary as a plain-text table."""
    w, h = summary["sensor"]
    src = summary["provenance"].get("source", "")
    lines = [
        f"dataset {summary['name']!r} at {summary['root']} (sensor {w}x{h}{', ' + src if src else ''})",
        "",
    ]
    head = f"{'traverse':<12} {'split':<6} {'samples':>8} {'events':>13} {'duration':>10} {'route':>10}"
    lines += [head, "-" * len(head)]
    for r in summary["rows"]:
        lines.append(
            f"{r['traverse']:<12} {r['split']:<6} {r['samples']:>8d} {r['events']:>13,d} "
            f"{r['duration_s']:>9.1f}s {r['length_m'] / 1000:>8.2f}km"
        )
    lines += [
        "",
        f"chance level at Recall@1 (database: {summary['database']}, same split, {summary['radius_m']:g} m):",
    ]
    for s, c in summary["chance"].items():
        lines.append(
            f"  {s:<6} {c:.4f}" if c is not None else f"  {s:<6} n/a (no database samples)"
        )
    return "\n".join(lines)


def main(dataset: str | os.PathLike, database: str = "daytime") -> Path:
    """Print the summary of ``dataset``; returns its root."""
    summary = info(dataset, database)
    print(format_info(summary))
    return Path(summary["root"])
