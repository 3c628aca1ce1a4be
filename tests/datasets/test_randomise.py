"""Domain randomisation of the simulator's sensors: every knob within its range, the same
seed the same look, ``none`` today's look, the camera knobs doing what they say, and a
randomised route that ``evpr dataset check`` passes."""

import json
from dataclasses import fields

import numpy as np
import pytest

from evpr.core.errors import DatasetError
from evpr.datasets.simulate.cameras import CONSUMER, DAVIS_APS, Camera
from evpr.datasets.simulate.dvs import DvsConfig
from evpr.datasets.simulate.generate import RenderConfig
from evpr.datasets.simulate.randomise import (
    DVS_KNOBS,
    RANDOMISATIONS,
    Look,
    Randomisation,
    Range,
    draw,
    randomisation,
)

SENSORS = RANDOMISATIONS["sensors"]
TRAVERSES = ("daytime", "night")


def _value(look: Look, knob: str):
    """The value a look holds for ``knob`` (the field it sets)."""
    if knob == "theta_off_ratio":
        return look.dvs.theta_off / look.dvs.theta_on
    if knob == "rgb_wb":
        return [g for t in TRAVERSES for g in np.asarray(look.rgb_for(t).wb)[[0, 2]]]
    head, _, name = knob.partition("_")
    if head == "rgb":
        return getattr(look.rgb, name)
    if head == "aps":
        return getattr(look.aps, name)
    return getattr(look.dvs, knob)


@pytest.mark.parametrize("knob", sorted(SENSORS.knobs()))
def test_every_knob_stays_in_its_range_and_varies(knob):
    r = SENSORS.knobs()[knob]
    values = []
    for seed in range(25):
        v = np.atleast_1d(_value(draw(SENSORS, seed, TRAVERSES), knob)).astype(float)
        assert np.all((v >= r.low - 1e-9) & (v <= r.high + 1e-9)), (knob, v)
        if r.integer:
            assert np.all(v == np.round(v))
        values.extend(v.tolist())
    assert np.ptp(values) > 0.25 * (r.high - r.low)  # it spans its range, not one value


def test_the_same_seed_gives_the_same_look_and_none_is_todays():
    a, b = draw(SENSORS, 7, TRAVERSES), draw(SENSORS, 7, TRAVERSES)
    assert a == b and a.drawn == b.drawn
    assert draw(SENSORS, 8, TRAVERSES) != a
    plain = draw(RANDOMISATIONS["none"], 7, TRAVERSES)
    assert plain == Look() and plain.dvs == DvsConfig() and plain.rgb == CONSUMER
    assert plain.aps == DAVIS_APS and not plain.drawn and RenderConfig(0, TRAVERSES).look == plain
    # a preset with one knob changes that one only
    one = draw(Randomisation("x", theta_on=Range(0.4, 0.4)), 3, TRAVERSES)
    assert one.dvs.theta_on == 0.4 and one.rgb == CONSUMER and one.aps == DAVIS_APS
    assert one.dvs.theta_off == pytest.approx(0.4 * DvsConfig().theta_off / DvsConfig().theta_on)


def test_white_balance_differs_between_traverses_only():
    look = draw(SENSORS, 4, TRAVERSES)
    day, night = look.rgb_for("daytime"), look.rgb_for("night")
    assert day.wb != night.wb and day.wb[1] == night.wb[1] == 1.0
    rest = [f.name for f in fields(day) if f.name != "wb"]
    assert all(getattr(day, n) == getattr(night, n) for n in rest)
    json.dumps(look.drawn)  # recorded in dataset.json as it is


def test_a_fleet_draws_an_event_camera_per_traverse_and_the_rest_as_sensors():
    fleet = RANDOMISATIONS["fleet"]
    assert fleet.knobs() == SENSORS.knobs() and fleet.to_dict()["dvs_per_traverse"] is True
    traverses = ("daytime", "night", "sunset1", "morning")
    look, plain = draw(fleet, 5, traverses), draw(SENSORS, 5, traverses)
    # the map's camera is one car's: the same optics and white balances as `sensors`
    assert (look.rgb, look.aps, look.rgb_wb) == (plain.rgb, plain.aps, plain.rgb_wb)
    cams = [look.dvs_for(t) for t in traverses]
    assert len({c.theta_on for c in cams}) == len(traverses)  # each robot its own camera
    assert look.dvs == DvsConfig()  # the route-wide one drives no traverse
    for t, c in zip(traverses, cams, strict=True):
        for knob in DVS_KNOBS:
            r = fleet.knobs()[knob]
            v = c.theta_off / c.theta_on if knob == "theta_off_ratio" else getattr(c, knob)
            assert r.low - 1e-9 <= v <= r.high + 1e-9, (t, knob, v)
        assert look.drawn["dvs_by_traverse"][t]["theta_on"] == pytest.approx(c.theta_on)
    # a traverse's camera depends on its name, not on which others the route has
    assert draw(fleet, 5, ("night",)).dvs_for("night") == look.dvs_for("night")
    assert draw(fleet, 5, traverses) == look and draw(fleet, 6, traverses) != look
    assert not (set(DVS_KNOBS) & set(look.drawn))  # no route-wide DVS draw recorded
    json.dumps(look.drawn)


def test_bad_ranges_and_unknown_presets():
    with pytest.raises(DatasetError, match="low <= high"):
        Range(2.0, 1.0)
    with pytest.raises(DatasetError, match="log-uniform"):
        Range(0.0, 1.0, log=True)
    with pytest.raises(DatasetError, match="unknown randomisation 'x'.*none, sensors, fleet"):
        randomisation("x")


def _scene(h: int, w: int) -> np.ndarray:
    """(H, W, 3) radiance: vertical bars, brighter in red."""
    bars = ((np.arange(w) // 16) % 2).astype(np.float32)[None, :, None]
    return np.broadcast_to((bars * np.float32([3.0, 2.0, 1.0]) + 0.5) * 300, (h, w, 3)).copy()


def test_camera_knobs_at_their_defaults_change_nothing():
    cam = Camera(CONSUMER, seed=0)
    L = _scene(CONSUMER.height, CONSUMER.width)
    assert cam.optics(L) is L  # no lens, blur or white balance: the very radiance


@pytest.mark.parametrize("knob", ["wb", "blur_px", "k1", "jpeg_quality"])
def test_camera_knobs_do_what_they_say(knob):
    from dataclasses import replace

    spec = {
        "wb": {"wb": (1.3, 1.0, 0.7)},
        "blur_px": {"blur_px": 2.0},
        "k1": {"k1": -0.2},
        "jpeg_quality": {"jpeg_quality": 20},
    }[knob]
    plain, cam = Camera(CONSUMER, seed=0), Camera(replace(CONSUMER, **spec), seed=0)
    L = _scene(CONSUMER.height, CONSUMER.width)
    a = plain.expose(L, 2000.0, 1.0, np.random.default_rng(0)).astype(float)
    b = cam.expose(L, 2000.0, 1.0, np.random.default_rng(0)).astype(float)
    if knob == "wb":  # BGR: more red, less blue
        assert b[..., 2].mean() > a[..., 2].mean() and b[..., 0].mean() < a[..., 0].mean()
    elif knob == "blur_px":  # softer edges (the column profile, noise averaged out)
        pa, pb = a.mean(axis=(0, 2)), b.mean(axis=(0, 2))
        assert np.abs(np.diff(pb)).max() < 0.6 * np.abs(np.diff(pa)).max()
    elif knob == "k1":  # the centre stays, the corners move
        h, w = CONSUMER.height // 2, CONSUMER.width // 2
        assert np.abs(b[h - 2 : h + 2, w - 8 : w + 8] - a[h - 2 : h + 2, w - 8 : w + 8]).mean() < 3
        assert np.abs(b[:40, :40] - a[:40, :40]).mean() > 10
    else:  # blockier: differs from the plain image, not by much
        assert 0 < np.abs(b - a).mean() < 10


@pytest.mark.slow
def test_a_fleet_route_records_each_traverse_camera_and_its_events_differ(tmp_path):
    from evpr.datasets.format import Dataset
    from evpr.datasets.simulate import simulate

    kw = dict(preset="tiny", seed=3, traverses=["daytime", "night"], workers=1)
    fleet = simulate(tmp_path / "f", randomise="fleet", **kw)
    sensors = simulate(tmp_path / "s", randomise="sensors", **kw)
    meta = json.loads((fleet / "dataset.json").read_text())["provenance"]
    look = draw(RANDOMISATIONS["fleet"], 3, ("daytime", "night"))
    for t in ("daytime", "night"):
        assert meta["dvs_by_traverse"][t]["theta_on"] == pytest.approx(look.dvs_for(t).theta_on)
    a, b = Dataset.open(fleet), Dataset.open(sensors)
    # the same world and sample times; other event cameras, so other events
    assert [s.t_us for s in a.samples("night")] == [s.t_us for s in b.samples("night")]
    assert len(a.events("night")) != len(b.events("night"))


@pytest.mark.slow
def test_a_randomised_route_passes_the_dataset_check(tmp_path):
    from evpr.datasets.check import check
    from evpr.datasets.simulate import simulate
    from evpr.datasets.simulate.generate import scenario_of

    out = simulate(
        tmp_path / "r", preset="tiny", seed=3, traverses=["night"], randomise="full", workers=1
    )
    meta = json.loads((out / "dataset.json").read_text())
    rand, full = meta["provenance"]["randomisation"], RANDOMISATIONS["full"]
    look = draw(full, 3, ("night",))
    assert rand["preset"] == "full" and rand["drawn"] == json.loads(json.dumps(look.drawn))
    assert meta["provenance"]["dvs"]["theta_on"] == pytest.approx(rand["drawn"]["theta_on"])
    # the scene and the night's light it was rendered in
    assert meta["provenance"]["scene"]["hue_deg"] == look.scene.hue_deg
    night = meta["provenance"]["scenarios"]["night"]
    assert night["lamps"] == pytest.approx(scenario_of("night", look).lamps) != 1.0
    report = check(out)
    assert report.ok, report.problems
