"""The second, independent world: its event model, its rasteriser, its split plan, and a route
that ``evpr dataset check`` passes and that re-renders sample for sample."""

import math

import cv2
import numpy as np
import pytest

from evpr.core.errors import DatasetError
from evpr.datasets.altworld import GAP_PLACES, SPACING_M, generate, plan
from evpr.datasets.altworld.events import EventCamera, EventModel
from evpr.datasets.altworld.raster import Light, View, render
from evpr.datasets.altworld.scene import Quad, Street

DAY = Light(1.0, 0.0, 45, 0, (0.1, 0.1, 0.1), (0.1, 0.1, 0.1))  # the wall 1.0, the sky 0.1


@pytest.mark.parametrize("ratio", [1.5, 3.0])
def test_a_brightness_step_gives_floor_log_ratio_over_c_on_events(ratio):
    cam = EventCamera(8, 6, EventModel(c_on=0.2, c_off=0.2, c_sigma=0.0, noise_hz=0.0, eps=0.0))
    frames = [(0, np.full((6, 8), 1.0)), (1000, np.full((6, 8), ratio))]
    ev = cam.burst(frames, np.random.default_rng(0))
    per_pixel = np.bincount(ev["y"].astype(int) * 8 + ev["x"], minlength=48)
    # the memorised levels start within half a threshold of the input
    want = math.log(ratio) / 0.2
    assert np.all(ev["p"] == 1) and np.all((ev["t"] > 0) & (ev["t"] <= 1000))
    assert np.all((per_pixel >= math.floor(want - 0.5)) & (per_pixel <= math.floor(want + 0.5)))
    assert np.all(np.diff(ev["t"]) >= 0)


def test_no_change_gives_only_background_noise_and_thresholds_vary_per_pixel():
    model = EventModel(noise_hz=50.0)
    cam = EventCamera(40, 30, model, seed=1)
    still = [(t, np.full((30, 40), 0.5)) for t in range(0, 20_001, 2500)]
    ev = cam.burst(still, np.random.default_rng(0))
    expected = 50.0 * 40 * 30 * 0.02
    assert abs(len(ev) - expected) < 5 * math.sqrt(expected)
    assert cam.c_on.std() > 0.02 and not np.array_equal(cam.c_on, cam.c_off)


def _wall(distance_m: float) -> Street:
    """One white wall 4 m wide and 3 m high, ``distance_m`` ahead (east) of the origin."""
    q = Quad(
        np.array([distance_m, 2.0, 0.0]),
        np.array([0.0, -4.0, 0.0]),
        np.array([0.0, 0.0, 3.0]),
        np.full((48, 64, 3), 255, np.uint8),
        None,
        np.array([-1.0, 0.0, 0.0]),
    )
    xy = np.stack([np.arange(3.0), np.zeros(3)], 1)
    return Street(xy, np.zeros(3), [q], np.zeros((0, 3)))


def test_a_wall_ahead_lands_where_the_pinhole_puts_it_and_one_behind_is_not_drawn():
    view = View(120, 90, 90.0, height_m=1.5)
    img = render(_wall(10.0), np.zeros(2), 0.0, view, DAY)
    f = view.k()[0, 0]
    lit = img[..., 0] > 0.9
    cols = np.flatnonzero(lit.any(0))
    assert abs(cols.min() - (60 - f * 2 / 10)) <= 1.5 and abs(cols.max() - (60 + f * 2 / 10)) <= 1.5
    rows = np.flatnonzero(lit.any(1))  # from 1.5 m above the camera to 1.5 m below it
    assert (
        abs(rows.min() - (45 - f * 1.5 / 10)) <= 1.5
        and abs(rows.max() - (45 + f * 1.5 / 10)) <= 1.5
    )
    behind = render(_wall(-10.0), np.zeros(2), 0.0, view, DAY)
    assert not (behind[..., 0] > 0.9).any()


def test_the_split_plan_is_contiguous_with_gaps():
    layout = plan(40)
    names = [s for _, s in layout]
    assert names == sorted(names, key=["train", "val", "test"].index)
    idx = {s: [k for k, n in layout if n == s] for s in ("train", "val", "test")}
    for a, b in (("train", "val"), ("val", "test")):
        assert (min(idx[b]) - max(idx[a]) - 1) * SPACING_M >= 40 and GAP_PLACES * SPACING_M > 35
    for bad in ({"seed": -1}, {"places": 5}, {"traverses": ("noon",)}):
        with pytest.raises(DatasetError):
            generate("/nonexistent/x", **bad)


@pytest.mark.slow
def test_a_route_passes_the_check_and_re_renders_sample_for_sample(tmp_path):
    from evpr.datasets.altworld.sample import SampleMaker
    from evpr.datasets.check import check
    from evpr.datasets.format import Dataset

    out = generate(tmp_path / "alt", seed=3, places=20, traverses=("daytime", "night"), workers=2)
    rep = check(out)
    assert rep.ok, rep.problems
    ds = Dataset.open(out)
    assert ds.meta["provenance"]["generator"] == "evpr.datasets.altworld"
    assert ds.traverses == ["daytime", "night"]
    layout = plan(20)
    maker = SampleMaker(3, (layout[-1][0] + 3) * SPACING_M)
    k, split = layout[12]
    got = maker.sample("night", 1, k, (k + 1.5) * SPACING_M)
    s = ds.samples("night")[12]
    assert s.split == split and got["t_us"] == s.t_us
    assert (got["lat"], got["lon"]) == pytest.approx((s.lat, s.lon), abs=1e-7)
    ev = ds.events("night").window(got["t_us"] - 30_000, got["t_us"])
    assert np.array_equal(ev, got["events"])
    assert np.array_equal(cv2.imread(str(s.aps), cv2.IMREAD_GRAYSCALE), got["aps"])
