"""Domain randomisation of the simulator: the event camera, the frame cameras, the scene and
the light.

Weights trained on one renderer learn its look: its contrast thresholds, its noise, its
camera's field of view, tone curve and colour. A real camera is one more draw only if the
training routes were drawn from a wide enough family (Tobin et al., "Domain randomization for
transferring deep neural networks from simulation to the real world", IROS 2017; the event
simulators ESIM and v2e randomise the DVS parameters below the same way: Hu et al., v2e,
CVPRW 2021).

A :class:`Randomisation` is a set of knob ranges (:class:`Range`); :func:`draw` turns one and a
route's seed into a :class:`Look`: the DVS parameters and the RGB and APS camera specs of that
route. In ``sensors`` one sensor drives every traverse of a route, so the DVS and the optics
are drawn per route; the RGB camera's white balance, a setting the camera picks in each light,
per traverse. In ``fleet`` the map (the RGB camera) is one car's, but each traverse is driven by
another robot with its own event camera: the DVS is drawn per traverse (same ranges), so one
route trains on a family of event cameras, not one. The draws use their own random stream, so a
randomised route has the same world, route and sample times as the plain one of its seed.

The scene knobs (:class:`~evpr.datasets.simulate.scene.SceneStyle`: the street grammar and the
materials) are drawn per route (in a ``city``, some per district), the light knobs
(:class:`~evpr.datasets.simulate.light.LightStyle`: the sun, the weather, the city's lights)
per traverse, each from its own stream.

The preset ``none`` (the default) draws nothing: today's look, byte for byte. ``sensors`` and
``fleet`` span the sensor ranges below, ``scene`` the scene and light ranges, ``city`` the
same with the district knobs per district, ``full`` the sensors and the scene
(:data:`RANDOMISATIONS`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from evpr.core.errors import DatasetError
from evpr.datasets.simulate.cameras import CONSUMER, DAVIS_APS, CameraSpec
from evpr.datasets.simulate.dvs import DvsConfig
from evpr.datasets.simulate.light import LIGHT_KNOBS, LIGHT_RANGES, LightStyle, draw_light
from evpr.datasets.simulate.ranges import Range
from evpr.datasets.simulate.scene import (
    DISTRICT_KNOBS,
    SCENE_KNOBS,
    SCENE_RANGES,
    SceneStyle,
    draw_scene,
)


@dataclass(frozen=True)
class Randomisation:
    """Knob ranges; a knob left None keeps today's value. Units as in
    :class:`~evpr.datasets.simulate.dvs.DvsConfig` and
    :class:`~evpr.datasets.simulate.cameras.CameraSpec`.

    Attributes:
        theta_on: DVS ON contrast threshold (log units; the DAVIS346 runs ~0.2-0.3).
        theta_off_ratio: OFF threshold over ON (DAVIS346 datasheet: 22.5 % / 14.3 % ~ 1.6).
        theta_sigma: pixel-to-pixel spread of the thresholds (log units).
        refractory_us: DVS dead time after an event.
        cutoff_hz: DVS photoreceptor bandwidth in bright light.
        leak_hz, shot_hz: DVS leak events and dark shot noise, per pixel and second.
        hot_pixels: DVS hot pixels.
        rgb_hfov_deg: the RGB camera's horizontal field of view.
        rgb_target: its auto-exposure target (mean signal, fraction of full scale).
        rgb_gamma: its tone-curve exponent.
        rgb_saturation: its colour saturation.
        rgb_read_noise: its read noise, electrons.
        rgb_blur_px: its optical blur (Gaussian sigma, pixels).
        rgb_k1: its radial lens distortion (< 0: barrel).
        rgb_jpeg_quality: the quality its own JPEG compression leaves.
        rgb_wb: white balance: red and blue gains over green, each (per traverse).
        aps_gamma, aps_read_noise: the DAVIS APS's tone curve and read noise.
        dvs_per_traverse: draw the DVS knobs anew for each traverse (a fleet of event cameras)
            rather than once for the route.
        scene_per_district: draw the district knobs of the scene
            (:data:`~evpr.datasets.simulate.scene.DISTRICT_KNOBS`) anew for each district (a
            city of many streets in one route) rather than once for the route.
        district_weights ... ground_gain: the scene knobs, per route, as the fields of
            :class:`~evpr.datasets.simulate.scene.SceneStyle` (``district_weights``: each of
            the five weights drawn from the range).
        sun_azimuth_offset_deg ... lit_scale: the light knobs, per traverse, as the fields of
            :class:`~evpr.datasets.simulate.light.LightStyle`.
    """

    name: str
    dvs_per_traverse: bool = False
    scene_per_district: bool = False
    theta_on: Range | None = None
    theta_off_ratio: Range | None = None
    theta_sigma: Range | None = None
    refractory_us: Range | None = None
    cutoff_hz: Range | None = None
    leak_hz: Range | None = None
    shot_hz: Range | None = None
    hot_pixels: Range | None = None
    rgb_hfov_deg: Range | None = None
    rgb_target: Range | None = None
    rgb_gamma: Range | None = None
    rgb_saturation: Range | None = None
    rgb_read_noise: Range | None = None
    rgb_blur_px: Range | None = None
    rgb_k1: Range | None = None
    rgb_jpeg_quality: Range | None = None
    rgb_wb: Range | None = None
    aps_gamma: Range | None = None
    aps_read_noise: Range | None = None
    district_weights: Range | None = None
    district_length_scale: Range | None = None
    setback_offset_m: Range | None = None
    height_scale: Range | None = None
    gap_scale: Range | None = None
    cross_street_spacing_scale: Range | None = None
    lamp_spacing_scale: Range | None = None
    bg_tree_share: Range | None = None
    tree_scale: Range | None = None
    vehicles_scale: Range | None = None
    hue_deg: Range | None = None
    saturation: Range | None = None
    albedo_gain: Range | None = None
    grain_scale: Range | None = None
    ground_gain: Range | None = None
    sun_azimuth_offset_deg: Range | None = None
    sun_elevation_offset_deg: Range | None = None
    sun_gain: Range | None = None
    sky_gain: Range | None = None
    haze_scale: Range | None = None
    lamp_gain: Range | None = None
    lit_scale: Range | None = None

    def knobs(self) -> dict[str, Range]:
        """The knobs this preset draws, by name."""
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name not in ("name", "dvs_per_traverse", "scene_per_district")
            and getattr(self, f.name) is not None
        }

    def to_dict(self) -> dict:
        d = {"preset": self.name, "ranges": {k: asdict(r) for k, r in self.knobs().items()}}
        if self.dvs_per_traverse:
            d["dvs_per_traverse"] = True
        if self.scene_per_district:
            d["scene_per_district"] = True
        return d


#: The knobs of the event camera (drawn per traverse when ``dvs_per_traverse``).
DVS_KNOBS = (
    "theta_on",
    "theta_off_ratio",
    "theta_sigma",
    "refractory_us",
    "cutoff_hz",
    "leak_hz",
    "shot_hz",
    "hot_pixels",
)

#: The ranges of the ``sensors`` and ``fleet`` presets.
_SENSORS = dict(
    theta_on=Range(0.15, 0.45),
    theta_off_ratio=Range(0.9, 1.6),
    theta_sigma=Range(0.01, 0.07),
    refractory_us=Range(50.0, 1500.0, log=True),
    cutoff_hz=Range(100.0, 1500.0, log=True),
    leak_hz=Range(0.01, 1.0, log=True),
    shot_hz=Range(0.2, 8.0, log=True),
    hot_pixels=Range(0, 60, integer=True),
    rgb_hfov_deg=Range(60.0, 90.0),
    rgb_target=Range(0.12, 0.32),
    rgb_gamma=Range(1 / 2.8, 1 / 1.8),
    rgb_saturation=Range(0.6, 1.3),
    rgb_read_noise=Range(1.5, 10.0, log=True),
    rgb_blur_px=Range(0.0, 1.5),
    rgb_k1=Range(-0.2, 0.05),
    rgb_jpeg_quality=Range(35, 95, integer=True),
    rgb_wb=Range(0.8, 1.25),
    aps_gamma=Range(1 / 2.6, 1 / 1.9),
    aps_read_noise=Range(6.0, 24.0, log=True),
)

RANDOMISATIONS: dict[str, Randomisation] = {
    "none": Randomisation("none"),
    "sensors": Randomisation("sensors", **_SENSORS),
    "fleet": Randomisation("fleet", dvs_per_traverse=True, **_SENSORS),
    "scene": Randomisation("scene", **SCENE_RANGES, **LIGHT_RANGES),
    "city": Randomisation("city", scene_per_district=True, **SCENE_RANGES, **LIGHT_RANGES),
    "full": Randomisation("full", **_SENSORS, **SCENE_RANGES, **LIGHT_RANGES),
}


@dataclass(frozen=True)
class Look:
    """One route's sensors: the DVS parameters, the APS and RGB specs, the RGB white balance
    of each traverse that has its own (``rgb_wb``: traverse -> red, green, blue gains) and,
    in a fleet, the DVS of each traverse (``dvs_by_traverse``; else ``dvs`` drives them all);
    its scene (``scene``), the ranges it draws anew per district (``district_ranges``: a
    city; the world's builder draws them) and the light of each traverse that has its own
    (``light``)."""

    dvs: DvsConfig = DvsConfig()
    aps: CameraSpec = DAVIS_APS
    rgb: CameraSpec = CONSUMER
    rgb_wb: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    drawn: dict[str, object] = field(default_factory=dict)
    dvs_by_traverse: dict[str, DvsConfig] = field(default_factory=dict)
    scene: SceneStyle = SceneStyle()
    light: dict[str, LightStyle] = field(default_factory=dict)
    district_ranges: dict[str, Range] = field(default_factory=dict)

    def light_for(self, traverse: str) -> LightStyle:
        """The light adjustments of ``traverse`` (none: today's lighting)."""
        return self.light.get(traverse, LightStyle())

    def dvs_for(self, traverse: str) -> DvsConfig:
        """The event camera's parameters in ``traverse``."""
        return self.dvs_by_traverse.get(traverse, self.dvs)

    def rgb_for(self, traverse: str) -> CameraSpec:
        """The RGB camera's spec in ``traverse`` (its white balance, if it has its own)."""
        wb = self.rgb_wb.get(traverse)
        return self.rgb if wb is None else replace(self.rgb, wb=wb)


def randomisation(name: str) -> Randomisation:
    """The preset ``name`` of :data:`RANDOMISATIONS`; :class:`DatasetError` naming the known."""
    if name not in RANDOMISATIONS:
        raise DatasetError(f"unknown randomisation {name!r} (have: {', '.join(RANDOMISATIONS)})")
    return RANDOMISATIONS[name]


def draw(rand: Randomisation, seed: int, traverses: tuple[str, ...]) -> Look:
    """The :class:`Look` of the route of ``seed`` under ``rand`` (``none``: today's)."""
    knobs = rand.knobs()
    if not knobs:
        return Look()
    world_knobs = SCENE_KNOBS + LIGHT_KNOBS  # drawn from their own streams, below
    rng = np.random.default_rng([seed, 0xD0, 0x3A])
    v = {k: r.draw(rng) for k, r in knobs.items() if k != "rgb_wb" and k not in world_knobs}
    by_traverse: dict[str, DvsConfig] = {}
    drawn_dvs: dict[str, dict[str, float]] = {}
    if rand.dvs_per_traverse:
        for t in traverses:
            t_rng = np.random.default_rng([seed, 0xD0, 0x3C, *t.encode()])
            tv = {k: knobs[k].draw(t_rng) for k in DVS_KNOBS if k in knobs}
            by_traverse[t] = _dvs(tv)
            drawn_dvs[t] = {k: round(x, 6) for k, x in tv.items()}
        v = {k: x for k, x in v.items() if k not in DVS_KNOBS}
    dvs = _dvs(v)  # a fleet's route-wide DVS: today's, driving no traverse
    rgb = _spec(CONSUMER, v, "rgb")
    aps = _spec(DAVIS_APS, v, "aps")
    wb: dict[str, tuple[float, float, float]] = {}
    if "rgb_wb" in knobs:
        for t in traverses:
            wb_rng = np.random.default_rng([seed, 0xD0, 0x3B, *t.encode()])
            red, blue = knobs["rgb_wb"].draw(wb_rng), knobs["rgb_wb"].draw(wb_rng)
            wb[t] = (red, 1.0, blue)
    drawn: dict[str, object] = {k: round(x, 6) for k, x in v.items()}
    if wb:
        drawn["rgb_wb"] = {t: [round(g[0], 4), round(g[2], 4)] for t, g in wb.items()}
    if drawn_dvs:
        drawn["dvs_by_traverse"] = drawn_dvs
    per_district = {k: r for k, r in knobs.items() if k in DISTRICT_KNOBS}
    district_ranges = per_district if rand.scene_per_district else {}
    route_knobs = {k: r for k, r in knobs.items() if k not in district_ranges}
    scene, drawn_scene = draw_scene(route_knobs, seed)
    light, drawn_light = draw_light(knobs, seed, traverses)
    if drawn_scene:
        drawn["scene"] = drawn_scene
    if drawn_light:
        drawn["light"] = drawn_light
    return Look(dvs, aps, rgb, wb, drawn, by_traverse, scene, light, district_ranges)


def _dvs(v: dict[str, float]) -> DvsConfig:
    """Today's :class:`DvsConfig` with the DVS knobs of ``v`` that are drawn."""
    dvs = DvsConfig()
    on = v.get("theta_on", dvs.theta_on)
    ratio = v.get("theta_off_ratio", dvs.theta_off / dvs.theta_on)
    return replace(
        dvs,
        theta_on=on,
        theta_off=on * ratio,
        theta_sigma=v.get("theta_sigma", dvs.theta_sigma),
        refractory_us=v.get("refractory_us", dvs.refractory_us),
        cutoff_hz=v.get("cutoff_hz", dvs.cutoff_hz),
        leak_hz=v.get("leak_hz", dvs.leak_hz),
        shot_hz=v.get("shot_hz", dvs.shot_hz),
        hot_pixels=int(v.get("hot_pixels", dvs.hot_pixels)),
    )


def _spec(base: CameraSpec, v: dict[str, float], prefix: str) -> CameraSpec:
    """``base`` with the knobs ``<prefix>_<field>`` of ``v`` that it has."""
    names = {f.name for f in fields(CameraSpec)}
    changes: dict[str, object] = {}
    for k, x in v.items():
        head, _, name = k.partition("_")
        if head == prefix and name in names:
            changes[name] = int(x) if name == "jpeg_quality" else x
    return replace(base, **changes)
