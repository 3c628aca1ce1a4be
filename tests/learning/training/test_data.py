"""Triplet bookkeeping, input cache and augmentation on the tiny synthetic route."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.errors import EvprError
from evpr.core.geo import latlon_of, pairwise_m
from evpr.core.preprocess import default_spec
from evpr.datasets.format import Dataset
from evpr.events.frame import FrameConfig
from evpr.learning.training.data import (
    InputStore,
    build_eval_split,
    build_triplets,
    random_crop,
)


@pytest.fixture(scope="module")
def store(tiny_dataset, tmp_path_factory):
    ds = Dataset.open(tiny_dataset)
    cache = tmp_path_factory.mktemp("frames")
    return InputStore(ds, default_spec(64, 48, *ds.sensor), FrameConfig(), 1.25, cache)


def test_triplets_database_positives(store):
    ds = store.ds
    tr = build_triplets(ds, store, "event", "rgb", positives="database")
    assert set(tr.pools) == {"daytime"}
    assert {a.traverse for a in tr.anchors} == set(ds.traverses)  # anchors from every traverse
    assert all(a.split == "train" for a in tr.anchors)
    pool = tr.pools["daytime"]
    d = pairwise_m(latlon_of(tr.anchors), latlon_of(pool))
    np.testing.assert_array_less(d[np.arange(len(tr)), tr.positive], 10.0 + 1e-6)
    for i in range(len(tr)):  # negatives are farther than the 35 m evaluation radius
        assert (d[i][tr.far[i]] > 35.0).all() and (d[i][~tr.far[i]] <= 35.0).all()


def test_triplets_same_traverse_positives(store):
    tr = build_triplets(store.ds, store, "event", "rgb", positives="same")
    for a, pname, j in zip(tr.anchors, tr.anchor_pool, tr.positive, strict=True):
        assert pname == a.traverse and tr.pools[pname][j].index == a.index


def test_single_modality_never_pairs_a_sample_with_itself(store):
    tr = build_triplets(store.ds, store, "rgb", "rgb", positives="database")
    for a, j in zip(tr.anchors, tr.positive, strict=True):
        p = tr.pools["daytime"][j]
        assert (p.traverse, p.index) != (a.traverse, a.index)


def test_inputs_and_cache(store):
    s = store.ds.samples("night", "val")[:3]
    assert store.load(s, "event") == s
    x = store.batch(s, "event")
    assert x.shape == (3, 1, 48, 64) and x.dtype == np.float32
    assert x.min() >= -1.0 - 1e-6 and x.max() <= 1.0 + 1e-6  # (v/255 - 0.5) / 0.5
    rng = np.random.default_rng(0)
    xa = store.batch(s, "rgb" if store.load(s, "rgb") else "event", rng=rng, min_crop=0.8)
    assert xa.shape[0] == 3 and xa.shape[2:] == (48, 64)
    assert list(store.cache_dir.glob("frames-*.npz"))  # frames were written to the cache dir
    fresh = InputStore(store.ds, store.spec, FrameConfig(), 1.25, store.cache_dir)
    fresh.load(s, "event")
    np.testing.assert_array_equal(fresh.raw(s[0], "event"), store.raw(s[0], "event"))


def test_eval_split(store):
    sp = build_eval_split(store.ds, store, "event", "rgb", "val")
    assert all(d.traverse == "daytime" and d.split == "val" for d in sp.database)
    assert set(sp.queries) == set(store.ds.traverses)
    with pytest.raises(EvprError):
        build_triplets(store.ds, store, "event", "rgb", positives="other")


def test_random_crop():
    img = np.arange(100 * 80).reshape(80, 100).astype(np.uint8)
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = random_crop(img, rng, 0.8)
        assert 64 <= c.shape[0] <= 80 and 80 <= c.shape[1] <= 100
        assert abs(c.shape[1] / c.shape[0] - 1.25) < 0.05
    assert random_crop(img, rng, 1.0) is img


@pytest.mark.parametrize("modality", ["event", "rgb", "aps"])
def test_eval_views_are_the_serving_preprocessing(store, modality):
    """Validation and mining see exactly what export, the index builder and the service see:
    the raw input resized once (no detour through the crop cache)."""
    from evpr.learning.evaluation.methods import InputLoader

    s = store.load(store.ds.samples("daytime", "test")[:4], modality)
    assert s
    want = InputLoader(store.ds).batch(s, modality, store.spec)
    np.testing.assert_array_equal(store.batch(s, modality), want)


def test_edge_maps_of_cached_inputs(store):
    """The store keeps every input's edge-check map (packed): an event frame's edges, an
    image's Canny edges on the sensor grid, the same as computed from the raw input."""
    import cv2

    from evpr.events.edges import EdgeConfig, frame_edges, image_edges
    from evpr.learning.evaluation.methods import InputLoader

    ds = store.ds
    ev = store.load(ds.samples("night", "test")[:4], "event")
    im = store.load(ds.samples("daytime", "test")[:4], "rgb")
    w, h = EdgeConfig().grid(*ds.sensor)
    got = store.edges(ev, "event")
    assert got.shape == (len(ev), h, w) and got.dtype == bool
    loader = InputLoader(ds)
    spec = {"frame_width": ds.sensor[0], "frame_height": ds.sensor[1]}
    for s, e in zip(ev, got, strict=True):
        np.testing.assert_array_equal(e, frame_edges(loader._event_frame(s, spec)))
    for s, e in zip(im, store.edges(im, "rgb"), strict=True):
        np.testing.assert_array_equal(e, image_edges(cv2.imread(str(s.rgb)), ds.sensor))
    assert store.edges([], "rgb").shape == (0, h, w)
    empty = InputStore(ds, store.spec, FrameConfig(), 1.25)  # nothing loaded
    with pytest.raises(EvprError, match="no cached"):
        empty.edges(ds.samples("daytime", "train")[:1], "rgb")
