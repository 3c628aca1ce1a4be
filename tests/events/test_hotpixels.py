"""Hot-pixel filter: a pixel firing far more often than its neighbourhood is dropped."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import median_filter

from evpr.core.errors import EvprError
from evpr.events.frame import event_frame
from evpr.events.hotpixels import (
    HotPixelConfig,
    drop_pixels,
    filter_hot_pixels,
    find_hot_pixels,
    hot_pixel_mask,
    pixel_counts,
)
from evpr.events.types import make_events


def events_from_counts(counts: np.ndarray, seed: int = 0) -> np.ndarray:
    """Events with the given count (H, W) per pixel, in random time order then sorted."""
    ys, xs = np.nonzero(counts)
    reps = counts[ys, xs]
    x, y = np.repeat(xs, reps), np.repeat(ys, reps)
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, 1_000_000, x.size))
    perm = rng.permutation(x.size)
    return make_events(x[perm], y[perm], t, rng.integers(0, 2, x.size))


def test_pixel_counts():
    e = make_events(np.array([0, 2, 2, 2]), np.array([1, 0, 0, 1]), np.arange(4), np.ones(4))
    assert pixel_counts(e, 3, 2).tolist() == [[0, 0, 2], [1, 0, 1]]


def test_hand_computed_mask():
    counts = np.full((7, 7), 3)
    counts[3, 3] = 31  # > 10 x median 3, >= 20: hot
    counts[1, 5] = 30  # 30 is not > 10 x 3: not hot
    counts[5, 1] = 19  # below min_count
    mask = hot_pixel_mask(counts)
    assert np.argwhere(mask).tolist() == [[3, 3]]
    # a 3x3 neighbourhood with a second hot pixel next to it still has median 3
    counts[3, 4] = 500
    assert np.argwhere(hot_pixel_mask(counts, HotPixelConfig(size=3))).tolist() == [[3, 3], [3, 4]]


def test_silent_neighbourhood():
    counts = np.zeros((9, 9), int)
    counts[4, 4] = 20
    assert hot_pixel_mask(counts)[4, 4]
    counts[4, 4] = 19
    assert not hot_pixel_mask(counts).any()


@pytest.mark.parametrize("size", [3, 5])
def test_mask_follows_the_documented_rule(size):
    rng = np.random.default_rng(size)
    counts = rng.poisson(4.0, (40, 50))
    hot_xy = [(3, 0), (10, 20), (49, 39), (25, 25), (26, 25)]
    for x, y in hot_xy:
        counts[y, x] = 400
    cfg = HotPixelConfig(size=size)
    median = median_filter(counts.astype(float), size=size, mode="nearest")
    expect = (counts >= cfg.min_count) & (counts > cfg.factor * median)
    assert np.array_equal(hot_pixel_mask(counts, cfg), expect)
    assert {tuple(p) for p in np.argwhere(expect)[:, ::-1]} == set(hot_xy)


def test_find_and_filter():
    counts = np.random.default_rng(1).poisson(2.0, (30, 40))
    counts[7, 11] = 1000
    counts[0, 39] = 250  # a corner pixel
    e = events_from_counts(counts)
    hot = find_hot_pixels(e, 40, 30)
    assert hot.tolist() == [[39, 0], [11, 7]]  # (x, y), by y then x
    kept, hot2 = filter_hot_pixels(e, 40, 30)
    assert np.array_equal(hot, hot2)
    assert len(kept) == len(e) - 1250
    assert np.all(np.diff(kept["t"]) >= 0)
    left = pixel_counts(kept, 40, 30)
    assert left[7, 11] == 0 and left[0, 39] == 0 and left.sum() == counts.sum() - 1250
    # a list found over a recording applies to any of its windows
    window = e[e["t"] < 100_000]
    kept_w, _ = filter_hot_pixels(window, 40, 30, hot=hot)
    assert not ((kept_w["x"] == 11) & (kept_w["y"] == 7)).any()
    assert drop_pixels(e, 40, 30, np.empty((0, 2))) is e


def test_hot_pixel_keeps_the_frame_from_collapsing():
    # a hot pixel pair next to each other survives denoising and marks a false edge
    counts = np.zeros((26, 34), int)
    counts[10, 5:30] = 2  # a real edge
    counts[20, 16] = counts[20, 17] = 300
    e = events_from_counts(counts)
    e["t"] = np.linspace(0, 24_000, len(e)).astype(np.int64)
    raw = event_frame(e, 34, 26)
    kept, hot = filter_hot_pixels(e, 34, 26)
    assert hot.tolist() == [[16, 20], [17, 20]]
    clean = event_frame(kept, 34, 26)
    assert raw[20, 16] == 0 and clean[20, 16] == 255 and (clean[10, 5:30] == 0).all()


@pytest.mark.parametrize("bad", [{"size": 4}, {"factor": 0.5}, {"min_count": 0}])
def test_bad_thresholds(bad):
    with pytest.raises(EvprError):
        HotPixelConfig(**bad)
