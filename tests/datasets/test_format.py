"""The dataset format: writer -> reader round trip, windows, atomicity, errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from evpr.core import geo
from evpr.core.errors import DatasetError, EventValidationError
from evpr.datasets.archive import BLOCK_EVENTS
from evpr.datasets.format import Dataset
from evpr.datasets.writer import DatasetWriter, encode_image
from evpr.events.types import EVENT_DTYPE, make_events

W, H = 346, 260


def _events(rng, n, t0, t1):
    t = np.sort(rng.integers(t0, t1, n))
    return make_events(rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n))


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    chunks = [
        _events(rng, n, i * 1_000_000, (i + 1) * 1_000_000)
        for i, n in enumerate([10, 70_000, 5, 140_000, 0, 3])
    ]
    allev = np.concatenate(chunks)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    aps = rng.integers(0, 255, (26, 34), dtype=np.uint8)
    w = DatasetWriter(root, "t", (W, H), (64, 48), {"source": "test"}, split={"method": "manual"})
    tw = w.traverse("daytime")
    for c in chunks:
        tw.append_events(c)
    tw.add_sample(1_500_000, -27.47, 153.02, img, aps, "train")
    tw.add_sample(3_500_000, -27.471, 153.021, None, aps, "test")
    w.traverse("night").add_sample(10, 0.5, 0.5, img, None, "val")
    assert not root.exists()  # built in a temporary sibling
    assert w.close() == root
    assert not list(tmp_path.glob("ds.tmp-*"))

    ds = Dataset.open(root)
    assert ds.name == "t" and ds.sensor == (W, H) and ds.traverses == ["daytime", "night"]
    assert ds.meta["provenance"] == {"source": "test"}
    assert ds.meta["split"]["counts"] == {"train": 1, "val": 1, "test": 1}
    s = ds.samples("daytime")
    assert [x.t_us for x in s] == [1_500_000, 3_500_000]
    assert s[0].rgb.is_file() and s[0].rgb.is_absolute() and s[1].rgb is None
    assert ds.samples("daytime", "test")[0].index == 1
    assert abs(s[1].lat + 27.471) < 1e-9

    ar = ds.events("daytime")
    assert len(ar) == len(allev)
    assert ar.t_first_us == allev["t"][0] and ar.t_last_us == allev["t"][-1]
    for t0, t1 in [
        (0, 10**7),
        (999_999, 1_000_000),
        (1_200_000, 3_900_000),
        (-5, 0),
        (2e6, 2e6 + 25_000),
    ]:
        m = (allev["t"] > t0) & (allev["t"] <= t1)
        got = ar.window(int(t0), int(t1))
        assert got.dtype == EVENT_DTYPE and np.array_equal(got, allev[m])
    st = ar.event_window(3_500_000)
    assert (st.width, st.height) == (W, H)
    assert np.array_equal(st.events, allev[(allev["t"] > 3_475_000) & (allev["t"] <= 3_500_000)])
    q = np.array([0, 1_500_000, 3_500_000, 9_000_000])
    exp = np.searchsorted(allev["t"], q, "right") - np.searchsorted(allev["t"], q - 25_000, "right")
    assert np.array_equal(ar.count_windows(q), exp)
    assert np.array_equal(np.concatenate(list(ar.iter_chunks(50_000))), allev)
    assert np.array_equal(pickle.loads(pickle.dumps(ar)).window(0, 10**7), allev)
    assert len(ds.events("night")) == 0 and ds.events("night").window(0, 100).size == 0


def test_ties_across_blocks(tmp_path):
    n = BLOCK_EVENTS * 2 + 7
    t = np.repeat(np.arange(0, n // 1000 + 1) * 10, 1000)[:n]
    ev = make_events(np.zeros(n), np.zeros(n), t, np.ones(n))
    with DatasetWriter(tmp_path / "d", "d", (W, H), None) as w:
        w.traverse("daytime").append_events(ev)
    ar = Dataset.open(tmp_path / "d").events("daytime")
    q = np.arange(-5, t[-1] + 15, 5)
    for side in ("left", "right"):
        assert np.array_equal(ar.searchsorted(q, side), np.searchsorted(t, q, side))


def test_writer_errors_and_atomicity(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError), DatasetWriter(root, "x", (W, H), None) as w:
        w.traverse("daytime").add_sample(0, 1, 1, None, None, "train")
        raise RuntimeError("boom")
    assert not root.exists() and not list(tmp_path.iterdir())
    w = DatasetWriter(root, "x", (W, H), None)
    tw = w.traverse("daytime")
    with pytest.raises(DatasetError, match="split"):
        tw.add_sample(0, 1, 1, None, None, "training")
    with pytest.raises(DatasetError, match="out of range"):
        tw.add_sample(0, 91, 1, None, None, "train")
    tw.append_events(make_events([1], [1], [100], [1]))
    with pytest.raises(EventValidationError, match="before"):
        tw.append_events(make_events([1], [1], [99], [1]))
    with pytest.raises(EventValidationError, match="sensor"):
        tw.append_events(make_events([W], [1], [200], [1]))
    w.close()
    with pytest.raises(DatasetError, match="already exists"):
        DatasetWriter(root, "x", (W, H), None)
    DatasetWriter(root, "y", (W, H), None, overwrite=True).close()
    assert Dataset.open(root).name == "y"


def test_open_errors(tmp_path):
    with pytest.raises(DatasetError, match="no such"):
        Dataset.open(tmp_path / "nope")
    with pytest.raises(DatasetError, match="dataset.json"):
        Dataset.open(tmp_path)
    with DatasetWriter(tmp_path / "d", "d", (W, H), None) as w:
        w.traverse("daytime")
    ds = Dataset.open(tmp_path / "d")
    with pytest.raises(DatasetError, match="sunset1"):
        ds.samples("sunset1")
    (tmp_path / "d" / "daytime" / "events.h5").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="HDF5"):
        len(ds.events("daytime"))


def test_geo():
    # one degree of latitude is ~111.2 km on the mean sphere
    assert abs(geo.distance_m(0, 0, 1, 0) - 111_195) < 5
    assert geo.distance_m(-27.47, 153.02, -27.47, 153.02) == 0.0
    a = np.array([[-27.47, 153.02], [-27.471, 153.02]])
    b = np.array([[-27.47, 153.02], [-27.47, 153.021], [-27.48, 153.03]])
    d = geo.pairwise_m(a, b)
    assert d.shape == (2, 3)
    assert np.allclose(d[1, 0], 111.2, atol=0.2)
    assert np.allclose(d, [[geo.distance_m(*p, *q) for q in b] for p in a])
    assert np.allclose(geo.cumulative_m(a), [0, d[1, 0]])


def test_pre_encoded_images_are_the_same_files(tmp_path):
    """Images passed as encode_image() bytes (the simulator's workers) give the same files as
    images passed as arrays."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    aps = rng.integers(0, 255, (26, 34, 3), dtype=np.uint8)
    files = []
    for k, (r, a) in enumerate(
        [(img, aps), (encode_image(img, ".jpg"), encode_image(aps, ".png"))]
    ):
        w = DatasetWriter(tmp_path / f"d{k}", "t", (W, H), (64, 48))
        w.traverse("daytime").add_sample(0, 1.0, 1.0, r, a, "train")
        root = w.close()
        s = Dataset.open(root).samples("daytime")[0]
        files.append((s.rgb.read_bytes(), s.aps.read_bytes()))
    assert files[0] == files[1]
