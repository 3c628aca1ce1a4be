"""Domain randomisation of the scene and the light: every knob within its range, the same seed
the same scene, today's world at the defaults, and each knob doing what it says."""

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.light import LIGHT_KNOBS, LightStyle
from evpr.datasets.simulate.randomise import RANDOMISATIONS, draw
from evpr.datasets.simulate.scenarios import SCENARIOS
from evpr.datasets.simulate.scene import DISTRICT_WEIGHTS, SCENE_KNOBS, SceneStyle, recolour

SCENE = RANDOMISATIONS["scene"]
TRAVERSES = ("daytime", "sunset2", "night")


def _values(knob: str, seed: int) -> list[float]:
    """What the look of ``seed`` under ``scene`` holds for ``knob`` (per traverse for the
    light, the five weights for the districts)."""
    look = draw(SCENE, seed, TRAVERSES)
    if knob in LIGHT_KNOBS:
        return [getattr(look.light_for(t), knob) for t in TRAVERSES]
    return list(np.atleast_1d(getattr(look.scene, knob)))


@pytest.mark.parametrize("knob", SCENE_KNOBS + LIGHT_KNOBS)
def test_every_scene_and_light_knob_stays_in_its_range_and_varies(knob):
    r = SCENE.knobs()[knob]
    values = [v for seed in range(25) for v in _values(knob, seed)]
    assert all(r.low - 1e-9 <= v <= r.high + 1e-9 for v in values), (knob, values)
    assert np.ptp(values) > 0.25 * (r.high - r.low)
    # today's value lies in the range: the family holds today's world
    today = getattr(SceneStyle() if knob in SCENE_KNOBS else LightStyle(), knob)
    assert all(r.low <= t <= r.high for t in np.atleast_1d(today))


def test_the_same_seed_gives_the_same_scene_and_the_sensor_presets_keep_todays():
    a, b = draw(SCENE, 7, TRAVERSES), draw(SCENE, 7, TRAVERSES)
    assert a == b and draw(SCENE, 8, TRAVERSES).scene != a.scene
    assert a.light_for("daytime") != a.light_for("night")  # the light is per traverse
    # a traverse's light depends on its name, not on which others the route has
    assert draw(SCENE, 7, ("night",)).light_for("night") == a.light_for("night")
    # the scene preset leaves the sensors alone, the sensor presets the scene
    plain = draw(RANDOMISATIONS["none"], 7, TRAVERSES)
    assert (a.dvs, a.rgb, a.aps, a.rgb_wb) == (plain.dvs, plain.rgb, plain.aps, plain.rgb_wb)
    for name in ("none", "sensors", "fleet"):
        look = draw(RANDOMISATIONS[name], 7, TRAVERSES)
        assert look.scene == SceneStyle() and not look.light and "scene" not in look.drawn
    # full = the sensors of `sensors` and the scene of `scene`, each from its own stream
    full = draw(RANDOMISATIONS["full"], 7, TRAVERSES)
    assert full.dvs == draw(RANDOMISATIONS["sensors"], 7, TRAVERSES).dvs
    assert (full.scene, full.light) == (a.scene, a.light)
    assert a.drawn["scene"]["height_scale"] == a.scene.height_scale
    assert a.drawn["light"]["night"]["lamp_gain"] == a.light_for("night").lamp_gain
    json.dumps(a.drawn)


def _plan(scene: SceneStyle, seed: int = 5, length_m: float = 400.0):
    rng = np.random.default_rng([seed, 0x57EE7])
    lo, hi = -W.BACK_M, length_m + W.FAR_M
    districts = W.plan_districts(rng, lo, hi, scene)
    inter = W.plan_intersections(rng, lo, hi, scene.cross_street_spacing_scale)
    front = W.plan_front_row(rng, lo, hi, districts, inter, [scene] * len(districts))
    bg = W.plan_bg_row(rng, lo, hi, scene.bg_tree_share)
    lamps = W.plan_lamps(rng, lo, hi, scene.lamp_spacing_scale)
    return districts, inter, front, bg, lamps


def test_the_default_scene_plans_todays_world():
    """The digest of a plain plan, taken before the scene knobs existed (numpy's streams are
    stable across versions): the defaults move no draw."""
    districts, inter, front, bg, lamps = _plan(SceneStyle())
    m = hashlib.sha256(repr([(round(a, 9), round(b, 9), k) for a, b, k in districts]).encode())
    for a in [inter, lamps] + [
        np.concatenate([r.s0, r.s1, r.d, r.h, r.depth]) for r in (front, bg)
    ]:
        m.update(np.round(a, 9).tobytes())
    assert m.hexdigest()[:16] == "8f99f509adcd6d82"
    assert dict(zip(W.DISTRICTS, DISTRICT_WEIGHTS, strict=True))["park"] == 0.1


def test_the_scene_knobs_shape_the_plan():
    base = _plan(SceneStyle(), length_m=3000.0)
    wide = _plan(SceneStyle(setback_offset_m=3.0), length_m=3000.0)[2]
    assert np.allclose(wide.d, base[2].d + 3.0) and np.array_equal(wide.s0, base[2].s0)
    tall = _plan(SceneStyle(height_scale=1.4), length_m=3000.0)[2]
    assert np.all(tall.h >= base[2].h) and tall.h.max() <= W.FACADE_H_M - 0.2
    shops = _plan(SceneStyle(district_weights=(0.9, 0.02, 0.02, 0.02, 0.02)), length_m=3000.0)[0]
    share = sum(b - a for a, b, k in shops if k == "commercial") / 3000.0
    assert share > sum(b - a for a, b, k in base[0] if k == "commercial") / 3000.0
    short = _plan(SceneStyle(district_length_scale=0.5), length_m=3000.0)[0]
    assert len(short) > len(base[0])
    assert len(_plan(SceneStyle(cross_street_spacing_scale=0.6), length_m=3000.0)[1]) > len(base[1])
    assert len(_plan(SceneStyle(lamp_spacing_scale=1.6), length_m=3000.0)[4]) < len(base[4])
    trees = _plan(SceneStyle(bg_tree_share=0.9), length_m=3000.0)[3]
    assert trees.style.count("trees") > base[3].style.count("trees")
    assert len(_plan(SceneStyle(gap_scale=2.5), length_m=3000.0)[2]) < len(base[2])


def test_the_vehicle_knob_scales_the_traffic():
    from evpr.datasets.simulate.route import TRAVERSES, Trajectory

    traj = Trajectory(TRAVERSES["daytime"], 3000.0, 4)
    counts = [len(traj.vehicles(3000.0, 4, k)) for k in (0.0, 1.0, 3.0)]
    assert counts[0] == 0 and counts[1] == len(traj.vehicles(3000.0, 4)) and counts[2] > counts[1]


def test_recolour_rotates_the_hue_scales_the_chroma_and_clips():
    px = np.array([[[200, 40, 40], [40, 200, 40], [90, 90, 90]]], np.uint8)
    same = px.copy()
    recolour(same, 0.0, 1.0, 1.0)
    assert np.array_equal(same, px)
    turned = px.copy()
    recolour(turned, 120.0, 1.0, 1.0)  # a third of a turn: red -> green, grey stays grey
    assert np.abs(turned[0, 0].astype(int) - [40, 200, 40]).max() <= 1
    assert np.array_equal(turned[0, 2], px[0, 2])
    grey = px.copy()
    recolour(grey, 0.0, 0.0, 1.0)
    assert np.all(grey[0, 0] == grey[0, 0, 0]) and abs(int(grey[0, 0, 0]) - 93) <= 1
    bright = px.copy()
    recolour(bright, 0.0, 1.0, 2.0)
    assert bright[0, 0, 0] == 255 and bright[0, 2, 0] == 180


def test_the_light_knobs_adjust_the_scenario_and_keep_day_and_night():
    day, night = SCENARIOS["daytime"], SCENARIOS["night"]
    assert LightStyle().apply(day) is day
    low = LightStyle(sun_elevation_offset_deg=-40.0, sun_gain=0.5, haze_scale=0.3)
    d = low.apply(day)
    assert d.sun_elevation_deg == 0.5 and d.sun == day.sun * 0.5 and d.haze_m == day.haze_m * 0.3
    n = LightStyle(sun_elevation_offset_deg=10.0, lamp_gain=2.0, lit_scale=20.0).apply(night)
    assert n.sun_elevation_deg == night.sun_elevation_deg and n.sun == 0.0  # a night stays one
    assert n.lamps == 2.0 and n.windows_lit == n.shops_lit == n.signs_lit == 1.0
    turned = LightStyle(sun_azimuth_offset_deg=60.0).apply(day)
    assert turned.sun_azimuth_deg == pytest.approx((day.sun_azimuth_deg + 60.0) % 360.0)
    assert replace(turned, sun_azimuth_deg=day.sun_azimuth_deg) == day


def test_a_scene_changes_the_painted_world_and_the_rendered_sample():
    from evpr.datasets.simulate import generate as G
    from evpr.datasets.simulate import route as R
    from evpr.datasets.simulate.worldgen import build_world

    plain, look = build_world(200.0, 3), draw(SCENE, 3, ("daytime",))
    assert plain.scene == SceneStyle()
    moved = build_world(200.0, 3, look.scene)
    assert moved.scene == look.scene and not np.array_equal(moved.atlas_rgb, plain.atlas_rgb)
    again = build_world(200.0, 3, look.scene)
    assert np.array_equal(again.atlas_rgb, moved.atlas_rgb)  # deterministic
    hue = build_world(200.0, 3, SceneStyle(hue_deg=30.0))  # materials only: the plan stays
    assert np.array_equal(hue.atlas_id, plain.atlas_id) and np.array_equal(hue.lamps, plain.lamps)
    assert not np.array_equal(hue.atlas_rgb, plain.atlas_rgb)
    cfg = G.RenderConfig(seed=3, traverses=("daytime",), look=look)
    a = G.SampleRenderer(moved, R.Route(200.0, 3), cfg).sample("daytime", 2, 100.0)
    b = G.SampleRenderer(plain, R.Route(200.0, 3), G.RenderConfig(3, ("daytime",))).sample(
        "daytime", 2, 100.0
    )
    assert a["t_us"] == b["t_us"] and not np.array_equal(a["rgb"], b["rgb"])
    assert G.scenario_of("daytime", look) == look.light_for("daytime").apply(SCENARIOS["daytime"])


def test_a_city_draws_the_district_knobs_per_district():
    from evpr.datasets.simulate.ranges import Range
    from evpr.datasets.simulate.scene import DISTRICT_KNOBS, draw_district_scenes
    from evpr.datasets.simulate.worldgen import build_world

    city = RANDOMISATIONS["city"]
    look = draw(city, 4, TRAVERSES)
    assert set(look.district_ranges) == set(DISTRICT_KNOBS) and city.to_dict()["scene_per_district"]
    # the route-wide draw holds the route knobs only; the districts draw the rest
    assert not set(DISTRICT_KNOBS) & set(look.drawn["scene"])
    assert look.scene.height_scale == 1.0 and look.scene.district_length_scale != 1.0
    world = build_world(1500.0, 4, look.scene, look.district_ranges)
    styles = world.district_scenes
    assert len(styles) == len(world.districts) > 2 and len({s.hue_deg for s in styles}) == len(
        styles
    )
    for s in styles:
        for k in DISTRICT_KNOBS:
            r = city.knobs()[k]
            assert r.low <= getattr(s, k) <= r.high
    # a district's draw does not depend on how many follow it
    assert draw_district_scenes(look.scene, look.district_ranges, 4, 5)[:3] == styles[:3]
    # each building stands where its own district puts it
    plain = build_world(1500.0, 4, look.scene)
    front, base = world.rows[(-1, "front")], plain.rows[(-1, "front")]  # planned first
    assert np.array_equal(front.s0[:1], base.s0[:1])
    first = world.scene_of(W.district_index(world.districts, front.s0[0]))
    assert front.d[0] == pytest.approx(base.d[0] + first.setback_offset_m)
    # one hue for every district paints the same atlas as that hue for the route
    one = build_world(600.0, 4, SceneStyle(), {"hue_deg": Range(30.0, 30.0)})
    assert np.array_equal(one.atlas_rgb, build_world(600.0, 4, SceneStyle(hue_deg=30.0)).atlas_rgb)


def test_the_command_line_offers_every_preset():
    from evpr.datasets.simulate.cli import RANDOMISATION_NAMES

    assert tuple(RANDOMISATIONS) == RANDOMISATION_NAMES
