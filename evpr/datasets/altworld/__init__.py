"""A second, independent synthetic world: for validation only, never trained on (issue #34).

Every route the shipped weights have met comes from one generator (:mod:`evpr.datasets.
simulate`): its facades, its renderer, its cameras, its DVS model. Whether weights *travel* is
measured on a world built another way: here a winding street of box buildings painted from its
own facade grammar (:mod:`.scene`), rasterised quad by quad (:mod:`.raster`, not ray cast),
under five lights of its own, seen by simpler cameras, and an event model of thresholded
log-frame differences with no photoreceptor, no dead time and uniform noise (:mod:`.events`).
It writes the dataset format, like ``evpr simulate``, in another city (Melbourne, not
Brisbane).

>>> from evpr.datasets.altworld import generate
>>> generate("data/alt", seed=0, places=300)   # doctest: +SKIP
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

from evpr.core.errors import DatasetError, is_int_at_least

log = logging.getLogger(__name__)

__all__ = ["TRAVERSES", "generate"]

#: The traverses it can drive (a light each: :data:`evpr.datasets.altworld.sample.LIGHTS`).
TRAVERSES = ("daytime", "sunset1", "morning", "sunrise", "night")
SPACING_M = 10.0
#: Places left out between two splits (50 m: more than the 35 m radius).
GAP_PLACES = 5
#: Val is 15 %: the served depth is chosen on it, and a val stretch of a few places lets a
#: depth spanning all of it win.
SPLIT_SHARES = (("train", 0.5), ("val", 0.15), ("test", 0.35))


def plan(places: int) -> list[tuple[int, str]]:
    """``[(place index along the street, split)]``: contiguous train, val and test stretches,
    :data:`GAP_PLACES` places apart."""
    out, k = [], 0
    for name, share in SPLIT_SHARES:
        n = max(1, int(round(share * places)))
        out += [(k + i, name) for i in range(n)]
        k += n + GAP_PLACES
    return out


def generate(
    out: str | Path,
    *,
    seed: int = 0,
    places: int = 300,
    traverses: tuple[str, ...] | None = None,
    overwrite: bool = False,
    workers: int | None = None,
) -> Path:
    """Write the other world's route of ``seed`` into ``out`` (a dataset directory; built
    beside it and renamed at the end): ``places`` places 10 m apart, each driven once per
    traverse (default: all of :data:`TRAVERSES`). An existing dataset is kept unless ``overwrite``. ``workers`` processes render
    whole traverses at once (default: the CPUs, at most one per traverse); every draw comes
    from ``(seed, traverse, place)``, so the output does not depend on them.

    Raises:
        DatasetError: a negative seed, fewer than 20 places, an unknown traverse.
    """
    from tqdm import tqdm

    from evpr.datasets.altworld.events import EventModel
    from evpr.datasets.altworld.sample import LIGHTS, SampleMaker, render_traverses
    from evpr.datasets.writer import DatasetWriter

    out = Path(out)
    if not is_int_at_least(seed, 0):
        raise DatasetError(f"seed {seed!r}: expected a non-negative integer")
    if not is_int_at_least(places, 20):
        raise DatasetError(f"places {places!r}: expected an integer >= 20")
    traverses = tuple(traverses or TRAVERSES)
    bad = [t for t in traverses if t not in TRAVERSES]
    if bad or not traverses:
        raise DatasetError(f"unknown traverse(s) {bad} (have: {', '.join(TRAVERSES)})")
    if (out / "dataset.json").is_file() and not overwrite:
        log.info("%s exists: skipped (overwrite to regenerate)", out)
        return out
    layout = plan(places)
    length_m = (layout[-1][0] + 3) * SPACING_M
    provenance = {
        "source": "synthetic",
        "synthetic": True,
        "generator": "evpr.datasets.altworld",
        "description": (
            "A second, independent synthetic world for validation only (never trained on): a "
            "winding street of box buildings, rasterised, with its own facades, lights, cameras "
            "and event model. NOT real recordings."
        ),
        "seed": seed,
        "places": places,
        "spacing_m": SPACING_M,
        "lights": {t: asdict(LIGHTS[t]) for t in traverses},
        "events": asdict(EventModel()),
    }
    split = {"method": "contiguous stretches along the street", "gap_places": GAP_PLACES}
    with DatasetWriter(out, "altworld", SampleMaker.SENSOR, SampleMaker.RGB, provenance, split=split,
                       overwrite=overwrite) as w:  # fmt: skip
        bar = tqdm(total=len(traverses) * len(layout), desc="altworld", unit="sample")
        jobs = [(seed, length_m, ti, name, layout, SPACING_M) for ti, name in
                enumerate(traverses)]  # fmt: skip
        for (_, _, _, name, _, _), samples in zip(
            jobs, render_traverses(jobs, workers), strict=True
        ):
            tw = w.traverse(name)
            for (_, split_name), res in zip(layout, samples, strict=True):
                tw.append_events(res["events"])
                tw.add_sample(res["t_us"], res["lat"], res["lon"], res["rgb"], res["aps"],
                              split_name)  # fmt: skip
                bar.update(1)
        bar.close()
    return out
