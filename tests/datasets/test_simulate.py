"""The synthetic route: DVS physics on tiny scenes, and the ``tiny`` dataset the other stages use."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from evpr.core.errors import DatasetError
from evpr.core.geo import pairwise_m
from evpr.datasets.format import Dataset
from evpr.datasets.simulate.dvs import DvsConfig, DvsSensor

QUIET = DvsConfig(leak_hz=0.0, shot_hz=0.0, hot_pixels=0)  # no background activity


def _burst(sensor, frames, seed=0):
    return sensor.burst(iter(frames), np.random.default_rng(seed))


def _edge(x0: float, w=40, h=8, lo=10.0, hi=40.0) -> np.ndarray:
    """A vertical edge at column ``x0`` (smooth over 2 px): dark left, bright right."""
    xs = np.arange(w, dtype=np.float32)
    ramp = np.clip((xs - x0) / 2 + 0.5, 0, 1)
    return np.broadcast_to(lo + (hi - lo) * ramp, (h, w)).astype(np.float32)


# --- DVS physics -------------------------------------------------------------------------------


def test_brightness_step_gives_on_events_between_renders():
    cfg = replace(QUIET, theta_sigma=0.0, refractory_us=0.0, cutoff_hz=1e7)  # ideal pixel
    sensor = DvsSensor(20, 10, cfg, seed=1)
    L0 = np.full((10, 20), 10.0, np.float32)
    frames = [(0, L0), (1000, L0), (2000, L0 * np.e)]  # +1 log unit between 1 and 2 ms
    ev = _burst(sensor, frames)
    assert len(ev) > 0 and np.all(ev["p"] == 1), "a brightening gives ON events only"
    assert np.all((ev["t"] > 1000) & (ev["t"] <= 2000)), "timestamps interpolated inside the step"
    per_px = np.bincount(ev["y"].astype(int) * 20 + ev["x"], minlength=200)
    # 1 log unit over ON thresholds of 0.25, from a memorised level uniformly within
    # (-0.3, +0.25) of the input: floor((1 + d) / 0.25) = 2 to 4 events per pixel between the
    # two renders, 3.36 on average
    assert per_px.min() >= 2 and per_px.max() <= 5
    assert per_px.mean() == pytest.approx((0.05 * 2 + 0.25 * 3 + 0.25 * 4) / 0.55, abs=0.3)
    assert np.all(np.diff(ev["t"]) >= 0)
    dark = _burst(sensor, [(0, L0), (1000, L0), (2000, L0 / np.e)])
    assert len(dark) > 0 and np.all(dark["p"] == 0), "a dimming gives OFF events only"


def test_log_response_global_gain_invariance():
    sensor = DvsSensor(40, 8, replace(QUIET, dark=1e-3), seed=2)
    times = list(range(0, 26_000, 1000))
    base = [(t, _edge(10 + t / 1000)) for t in times]  # an edge moving 1 px/ms
    bright = [(t, L * 50.0) for t, L in base]  # the same motion, 50 x brighter (sun vs lamp)
    ev1, ev2 = _burst(sensor, base), _burst(sensor, bright)
    assert len(ev1) > 50
    assert abs(len(ev1) - len(ev2)) <= 0.05 * len(ev1)
    img1 = np.zeros((8, 40), int)
    img2 = np.zeros((8, 40), int)
    np.add.at(img1, (ev1["y"], ev1["x"]), 1)
    np.add.at(img2, (ev2["y"], ev2["x"]), 1)
    assert np.abs(img1 - img2).sum() <= 0.05 * len(ev1)
    # a static scene gives nothing, however bright; a global change of light gives events
    static = _burst(sensor, [(t, _edge(10) * 50.0) for t in times])
    assert len(static) == 0


def test_refractory_period_bounds_the_rate():
    cfg = replace(QUIET, refractory_us=400.0, theta_sigma=0.0)
    sensor = DvsSensor(4, 4, cfg, seed=3)
    L0 = np.full((4, 4), 1.0, np.float32)
    frames = [(0, L0), (1000, L0), (2000, L0 * np.exp(6.0))]  # 6 log units in 1 ms
    ev = _burst(sensor, frames)
    for px in range(16):
        t = np.sort(ev["t"][(ev["y"].astype(int) * 4 + ev["x"]) == px])
        assert len(t) >= 2
        assert np.all(np.diff(t) >= 399), "events of one pixel are a refractory period apart"
        assert len(t) <= 1000 / 400 + 1  # 24 threshold crossings, at most 3 events
    free = _burst(DvsSensor(4, 4, replace(cfg, refractory_us=0.0), seed=3), frames)
    assert len(free) > 3 * len(ev)


def test_thresholds_are_per_pixel():
    cfg = replace(QUIET, theta_on=0.25, theta_sigma=0.03)
    sensor = DvsSensor(64, 64, cfg, seed=4)
    assert sensor.theta_on.std() == pytest.approx(0.03, rel=0.15)
    assert sensor.theta_on.mean() == pytest.approx(0.25, abs=0.005)
    assert not np.allclose(sensor.theta_on, sensor.theta_off)
    L0 = np.full((64, 64), 5.0, np.float32)
    frames = [(k * 1000, L0 * np.exp(0.1 * k)) for k in range(31)]  # slow ramp, 3 log units
    ev = _burst(sensor, frames)
    n = np.bincount(ev["y"].astype(int) * 64 + ev["x"], minlength=64 * 64)
    assert np.corrcoef(n, sensor.theta_on)[0, 1] < -0.5, "lower threshold, more events"
    same = DvsSensor(64, 64, cfg, seed=4)
    assert np.array_equal(same.theta_on, sensor.theta_on), "the fixed pattern is the sensor's"


def test_background_activity_grows_in_the_dark_and_hot_pixels_fire():
    cfg = DvsConfig(hot_pixels=3)
    sensor = DvsSensor(100, 100, cfg, seed=5)
    times = range(0, 26_000, 1000)
    dark = _burst(sensor, [(t, np.full((100, 100), 0.01, np.float32)) for t in times])
    bright = _burst(sensor, [(t, np.full((100, 100), 1000.0, np.float32)) for t in times])
    assert len(dark) > 4 * len(bright) > 0
    hot = set((sensor.hot_idx % 100 + 1000 * (sensor.hot_idx // 100)).tolist())
    pix = bright["x"].astype(int) + 1000 * bright["y"].astype(int)
    assert np.isin(pix, list(hot)).mean() > 0.3, "in bright light the hot pixels dominate"


# --- the tiny dataset --------------------------------------------------------------------------


def test_tiny_structure(tiny_dataset):
    ds = Dataset.open(tiny_dataset)
    meta = json.loads((tiny_dataset / "dataset.json").read_text())
    assert meta["provenance"]["synthetic"] is True and meta["provenance"]["source"] == "synthetic"
    assert ds.traverses == ["daytime", "night"]
    assert ds.sensor == (346, 260) and ds.rgb_size == (640, 480)
    for trav in ds.traverses:
        samples = ds.samples(trav)
        splits = [s.split for s in samples]
        assert {"train", "val", "test"} == set(splits)
        assert splits == sorted(splits, key=["train", "val", "test"].index), "contiguous stretches"
        assert splits.count("test") >= 40
        t = np.array([s.t_us for s in samples])
        assert np.all(np.diff(t) > 0)
        s0 = samples[0]
        assert cv2.imread(str(s0.rgb)).shape == (480, 640, 3)
        assert cv2.imread(str(s0.aps)).shape == (260, 346, 3)


def test_tiny_events_in_every_window_and_geographic_split(tiny_dataset):
    from evpr.datasets.check import check

    assert check(tiny_dataset).ok
    ds = Dataset.open(tiny_dataset)
    counts = {}
    for trav in ds.traverses:
        samples = ds.samples(trav)
        n = ds.events(trav).count_windows(np.array([s.t_us for s in samples]), 25_000)
        assert np.all(n > 500), f"{trav}: a window with few events"
        counts[trav] = float(np.median(n))
    assert 0.3 < counts["night"] / counts["daytime"] < 3.0, counts
    day, night = ds.samples("daytime"), ds.samples("night")
    pos = {k: np.array([[s.lat, s.lon] for s in v]) for k, v in (("d", day), ("n", night))}
    lab = {k: np.array([s.split for s in v]) for k, v in (("d", day), ("n", night))}
    d = pairwise_m(pos["n"], pos["d"])
    nearest = d.argmin(axis=1)
    assert np.all(d.min(axis=1) < 8.0), "every night place is revisited by day (jitter + GPS noise)"
    assert np.array_equal(lab["n"], lab["d"][nearest]), "a place is in one split in every traverse"
    cross = d[lab["n"][:, None] != lab["d"][None, :]]
    assert cross.min() > 35.0, "splits are farther apart than the evaluation radius"


def test_tiny_night_rgb_is_darker_and_noisier(tiny_dataset):
    ds = Dataset.open(tiny_dataset)

    def stats(trav, kind):
        imgs = [
            cv2.imread(str(getattr(s, kind)), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            for s in ds.samples(trav, "test")[::8]
        ]
        mean = np.mean([i.mean() for i in imgs])
        # noise: residual of a 3x3 median on the darker half of the image
        noise = np.mean(
            [
                np.abs(i - cv2.medianBlur(i.astype(np.uint8), 3)).mean() / max(i.mean(), 1)
                for i in imgs
            ]
        )
        return mean, noise

    for kind in ("rgb", "aps"):
        (m_day, n_day), (m_night, n_night) = stats("daytime", kind), stats("night", kind)
        assert m_night < 0.7 * m_day, kind
        assert n_night > n_day, kind


def test_deterministic_for_a_seed(tiny_dataset):
    """A sample re-rendered from scratch (another process, one worker) equals the dataset's."""
    from evpr.datasets.simulate import PRESETS
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.worldgen import build_world

    p = PRESETS["tiny"]
    layout = R.plan_places(p.places, p.spacing_m, p.test_min_m, p.val_frac, p.gap_m)
    world, route = build_world(layout.length_m, 0), R.Route(layout.length_m, 0)
    sr = G.SampleRenderer(
        world, route, G.RenderConfig(seed=0, traverses=p.traverses, vehicles=p.vehicles)
    )
    ds = Dataset.open(tiny_dataset)
    k = 17
    got = sr.sample("night", k, float(layout.s[k]))
    s = ds.samples("night")[k]
    assert got["t_us"] == s.t_us
    assert (got["lat"], got["lon"]) == pytest.approx((s.lat, s.lon), abs=1e-8)
    ev = ds.events("night").window(got["t_us"] - 100_000, got["t_us"])
    assert np.array_equal(ev, got["events"])
    assert np.array_equal(cv2.imread(str(s.aps)), got["aps"])
    ok, jpg = cv2.imencode(".jpg", got["rgb"], [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert np.array_equal(cv2.imread(str(s.rgb)), cv2.imdecode(jpg, cv2.IMREAD_COLOR))
    other = G.SampleRenderer(
        world, route, G.RenderConfig(seed=1, traverses=p.traverses, vehicles=False)
    )
    assert not np.array_equal(other.sample("night", k, float(layout.s[k]))["events"], got["events"])


@pytest.mark.slow
def test_the_same_bytes_whatever_the_number_of_workers(tiny_dataset, tmp_path):
    """The whole dataset, generated again by one worker, equals the session's (generated with
    the default, one worker per CPU: two in CI): every image file, frames.csv, dataset.json and
    event array."""
    import os

    import h5py

    from evpr.datasets.simulate import simulate

    assert len(os.sched_getaffinity(0)) >= 2 or pytest.skip("one CPU: nothing to compare")
    one = simulate(tmp_path / "one", preset="tiny", seed=0, workers=1)
    files = sorted(p.relative_to(tiny_dataset) for p in tiny_dataset.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    for rel in files:
        if rel.suffix == ".h5":
            with h5py.File(tiny_dataset / rel) as a, h5py.File(one / rel) as b:
                assert sorted(a) == sorted(b)
                for k in a:
                    assert np.array_equal(a[k][...], b[k][...]), (rel, k)
        else:
            assert (tiny_dataset / rel).read_bytes() == (one / rel).read_bytes(), rel


@pytest.mark.parametrize("traverse", ["daytime", "sunset1"])
def test_sample_does_not_depend_on_what_the_worker_rendered_before(traverse):
    """A sunlit sample renders the same whether it is a worker's first or its tenth: no state
    carries over from one sample to the next (the renderers' sun-glow caches are reset at
    every sample, so that 2-worker runs cannot depend on the worker schedule)."""
    from evpr.datasets.simulate import PRESETS
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.worldgen import build_world

    p = PRESETS["tiny"]
    layout = R.plan_places(p.places, p.spacing_m, p.test_min_m, p.val_frac, p.gap_m)
    world, route = build_world(layout.length_m, 0), R.Route(layout.length_m, 0)
    cfg = G.RenderConfig(seed=0, traverses=("daytime", "sunset1"), vehicles=p.vehicles)
    k = 20
    fresh = G.SampleRenderer(world, route, cfg).sample(traverse, k, float(layout.s[k]))
    busy = G.SampleRenderer(world, route, cfg)
    for j in range(k - 9, k):
        busy.sample(traverse, j, float(layout.s[j]))
    got = busy.sample(traverse, k, float(layout.s[k]))
    for key in ("rgb", "aps", "events"):
        assert np.array_equal(got[key], fresh[key]), key


@pytest.mark.parametrize("traverse", ["night", "sunset2", "daytime"])
def test_grey_render_of_one_pose_equals_the_whole_image_path(traverse):
    """A grey render of one pose composites its furniture only inside the windows where it
    can be opaque; a batch of poses takes the whole-image path. Both give the same image, bit
    for bit (night: headlights; sunset2: haze and sun glow), and the windows leave out part of
    the image (else the test would not test them)."""
    from evpr.datasets.simulate import PRESETS
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.worldgen import build_world

    p = PRESETS["tiny"]
    layout = R.plan_places(p.places, p.spacing_m, p.test_min_m, p.val_frac, p.gap_m)
    world, route = build_world(layout.length_m, 0), R.Route(layout.length_m, 0)
    sr = G.SampleRenderer(world, route, G.RenderConfig(seed=0, traverses=(traverse,)))
    lit, traj, rend = sr.lighting(traverse), sr.traj[traverse], sr.dvs_r
    for k in (5, 30, 50):
        pose = traj.pose(float(traj.t_at(float(layout.s[k]))))
        one = rend.render(pose, lit, vehicles=sr.veh[traverse])
        two = rend.render([pose, pose], lit, vehicles=sr.veh[traverse])
        assert np.array_equal(one, two[0]) and np.array_equal(one, two[1])
        wins = rend._fur_windows(rend.caster.cast([pose]))
        covered = sum((r.stop - r.start) * (c.stop - c.start) for r, c in wins)
        assert 0.2 < covered / one.size < 0.8


def test_existing_dataset_is_kept_and_bad_arguments(tiny_dataset, tmp_path):
    from evpr.datasets.simulate import simulate

    stamp = (tiny_dataset / "dataset.json").stat().st_mtime_ns
    assert simulate(tiny_dataset, preset="tiny") == tiny_dataset
    assert (tiny_dataset / "dataset.json").stat().st_mtime_ns == stamp
    with pytest.raises(DatasetError, match="preset"):
        simulate(tmp_path / "a", preset="huge")
    with pytest.raises(DatasetError, match="traverse"):
        simulate(tmp_path / "b", preset="tiny", traverses=["dusk"])
    with pytest.raises(DatasetError, match="places"):
        simulate(tmp_path / "c", preset="tiny", places=10)
    with pytest.raises(DatasetError, match="seed"):
        simulate(tmp_path / "d", preset="tiny", seed=-1)
    for w in (0, -2):
        with pytest.raises(DatasetError, match="workers"):
            simulate(tmp_path / "e", preset="tiny", workers=w)
    assert not any(tmp_path.iterdir())


def test_cli_registered(capsys):
    from evpr.cli import main

    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "--preset" in capsys.readouterr().out
    assert (
        main(["simulate", "--out", "/nonexistent/x", "--preset", "tiny", "--traverses", "dusk"])
        == 2
    )


def test_tiny_proxy_events_survive_the_night(tiny_dataset):
    """The paper's picture (Table II) on a model-free proxy: at night RGB nearest-neighbour
    retrieval against the daytime database collapses, event frames much less."""
    from evpr.datasets.simulate.proxy import proxy_table

    table = proxy_table(tiny_dataset)
    assert table["rgb"]["daytime"][1] == 1.0  # the database retrieves itself
    assert table["events"]["night"][1] >= table["rgb"]["night"][1] + 0.1, table
    assert table["events"]["night"][1] >= 0.3, table
