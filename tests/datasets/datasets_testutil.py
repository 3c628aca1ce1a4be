"""A small hand-made dataset for the dataset tests (written with the real writer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evpr.datasets.splits import split_by_distance
from evpr.datasets.writer import DatasetWriter
from evpr.events.types import make_events

W, H = 346, 260
LAT0, LON0 = -27.47, 153.02
M_PER_DEG_LAT = 111_195.0


def make_dataset(
    root: Path,
    traverses=("daytime", "night"),
    n: int = 60,
    spacing_m: float = 5.0,
    fractions=None,
    img_size=(64, 48),
    seed: int = 0,
) -> Path:
    """A straight route north, ``n`` samples ``spacing_m`` apart in every traverse.

    Each sample gets 200 events on 5 vertical lines in its 25 ms window, an RGB and an APS image whose
    brightness encodes the place. Splits by distance: 70 / 15 / 15 % unless ``fractions``.
    """
    rng = np.random.default_rng(seed)
    fractions = fractions or {"train": 0.7, "val": 0.15, "test": 0.15}
    along = np.arange(n) * spacing_m
    labels = split_by_distance(along, n * spacing_m, fractions)
    with DatasetWriter(root, "toy", (W, H), img_size, {"source": "unit test"}) as w:
        for k, name in enumerate(traverses):
            tw = w.traverse(name)
            t0 = 1_000_000 * (k + 1)
            for i in range(n):
                t = t0 + i * 500_000
                m = 200
                tt = np.sort(rng.integers(t - 24_000, t + 1, m))
                # events on 5 vertical edges whose position encodes the place
                x = (i * 7 + 60 * rng.integers(0, 5, m)) % W
                tw.append_events(make_events(x, rng.integers(0, H, m), tt, rng.integers(0, 2, m)))
                lat = LAT0 + along[i] / M_PER_DEG_LAT + rng.normal(0, 1e-6)
                img = np.full((img_size[1], img_size[0], 3), (i * 4) % 256, np.uint8)
                tw.add_sample(t, lat, LON0, img, img[..., 0], str(labels[i]))
    return root
