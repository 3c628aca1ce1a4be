"""The scene and the light of a route as knobs: what ``--randomise scene`` draws.

A :class:`SceneStyle` is one route's street grammar and materials (drawn per route: one city's
look): the mix and length of its districts, how far the facades stand from the road, how tall
and how far apart the buildings are, how often cross streets, lamps, trees and moving cars
come, and the colour, brightness and grain of its surfaces. A :class:`LightStyle` adjusts one
traverse's :class:`~evpr.datasets.simulate.scenarios.Scenario` (drawn per traverse: the hour,
the weather and the city's lights of that drive). Their defaults are today's world, value for
value, and leave every draw of the world's random streams where it was: a plain route is the
same bytes as before the knobs existed (docs/simulator.md, "Domain randomisation").

Domain randomisation of the scene follows Tobin et al. (IROS 2017) and Tremblay et al. (CVPRW
2018): a real street should look like one more draw of the family trained on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np

from evpr.datasets.simulate.ranges import Range

if TYPE_CHECKING:  # scenarios imports the world, which imports this module
    from evpr.datasets.simulate.scenarios import Scenario

#: The weights of today's district mix, in :data:`evpr.datasets.simulate.world.DISTRICTS`
#: order (commercial, residential, industrial, park, high-rise).
DISTRICT_WEIGHTS = (0.3, 0.3, 0.15, 0.1, 0.15)


@dataclass(frozen=True)
class SceneStyle:
    """One route's street grammar and materials; the defaults are today's world.

    Attributes:
        district_weights: the relative frequency of each district kind (``DISTRICTS`` order).
        district_length_scale: multiplies every district's length (today 120-420 m; parks
            80-180 m).
        setback_offset_m: metres added to every front building's setback (today 9.5-17 m from
            the road centre): the street's width between the facades. The road stays 12 m.
        height_scale: multiplies every front building's height (capped at the 16 m band).
        gap_scale: multiplies the gaps between front buildings.
        cross_street_spacing_scale: multiplies the distance between cross streets (110-320 m).
        lamp_spacing_scale: multiplies the distance between street lamps (26-38 m).
        bg_tree_share: the share of tree lines in the background row (today 0.45).
        tree_scale: multiplies the chance of a street tree in the furniture (vegetation).
        vehicles_scale: multiplies the moving vehicles per km of every traverse.
        hue_deg: rotates the hue of the facades and the background (materials), degrees.
        saturation: scales their colour saturation.
        albedo_gain: scales their albedo (clipped at 1).
        grain_scale: scales the noise grain of every surface (brick, concrete, asphalt).
        ground_gain: scales the albedo of the road and the footpaths.
    """

    district_weights: tuple[float, ...] = DISTRICT_WEIGHTS
    district_length_scale: float = 1.0
    setback_offset_m: float = 0.0
    height_scale: float = 1.0
    gap_scale: float = 1.0
    cross_street_spacing_scale: float = 1.0
    lamp_spacing_scale: float = 1.0
    bg_tree_share: float = 0.45
    tree_scale: float = 1.0
    vehicles_scale: float = 1.0
    hue_deg: float = 0.0
    saturation: float = 1.0
    albedo_gain: float = 1.0
    grain_scale: float = 1.0
    ground_gain: float = 1.0


@dataclass(frozen=True)
class LightStyle:
    """Adjustments to one traverse's lighting; the defaults change nothing.

    Attributes:
        sun_azimuth_offset_deg: added to the sun's azimuth (another hour or season).
        sun_elevation_offset_deg: added to the sun's elevation where the sun is up; it stays
            at least 0.5 deg above the horizon, and a night stays a night.
        sun_gain: scales the direct sun (clouds: below 1).
        sky_gain: scales the sky: its ambient light and the dome's radiance.
        haze_scale: scales the extinction length of the air (fog: below 1).
        lamp_gain: scales the street lamps' intensity where they are on.
        lit_scale: scales the shares of lit windows, shops and signs (at most all).
    """

    sun_azimuth_offset_deg: float = 0.0
    sun_elevation_offset_deg: float = 0.0
    sun_gain: float = 1.0
    sky_gain: float = 1.0
    haze_scale: float = 1.0
    lamp_gain: float = 1.0
    lit_scale: float = 1.0

    def apply(self, sc: Scenario) -> Scenario:
        """``sc`` under this light (``sc`` itself at the defaults)."""
        if self == LightStyle():
            return sc
        elevation = sc.sun_elevation_deg
        if sc.sun > 0:
            elevation = max(0.5, elevation + self.sun_elevation_offset_deg)
        lit = self.lit_scale
        return replace(
            sc,
            sun_elevation_deg=elevation,
            sun_azimuth_deg=(sc.sun_azimuth_deg + self.sun_azimuth_offset_deg) % 360.0,
            sun=sc.sun * self.sun_gain,
            sky=sc.sky * self.sky_gain,
            zenith=sc.zenith * self.sky_gain,
            horizon=sc.horizon * self.sky_gain,
            haze_m=sc.haze_m * self.haze_scale,
            lamps=sc.lamps * self.lamp_gain,
            windows_lit=min(1.0, sc.windows_lit * lit),
            shops_lit=min(1.0, sc.shops_lit * lit),
            signs_lit=min(1.0, sc.signs_lit * lit),
        )


#: The knobs of the scene (per route) and of the light (per traverse), by field name.
SCENE_KNOBS = tuple(f.name for f in fields(SceneStyle))
LIGHT_KNOBS = tuple(f.name for f in fields(LightStyle))


#: The ranges of the ``scene`` preset: the street grammar and materials per route, the light
#: per traverse (today's values inside every range).
SCENE_RANGES = dict(
    district_weights=Range(0.03, 0.5),
    district_length_scale=Range(0.5, 1.6),
    setback_offset_m=Range(-1.5, 5.0),
    height_scale=Range(0.7, 1.5),
    gap_scale=Range(0.3, 2.5),
    cross_street_spacing_scale=Range(0.6, 1.6),
    lamp_spacing_scale=Range(0.75, 1.6),
    bg_tree_share=Range(0.1, 0.85),
    tree_scale=Range(0.3, 2.0),
    vehicles_scale=Range(0.0, 3.0),
    hue_deg=Range(-35.0, 35.0),
    saturation=Range(0.4, 1.6),
    albedo_gain=Range(0.6, 1.4),
    grain_scale=Range(0.5, 2.5),
    ground_gain=Range(0.6, 1.5),
    sun_azimuth_offset_deg=Range(-60.0, 60.0),
    sun_elevation_offset_deg=Range(-3.0, 10.0),
    sun_gain=Range(0.3, 1.3, log=True),
    sky_gain=Range(0.6, 1.8, log=True),
    haze_scale=Range(0.3, 3.0, log=True),
    lamp_gain=Range(0.5, 2.0, log=True),
    lit_scale=Range(0.4, 2.5, log=True),
)


def draw_scene(knobs: dict[str, Range], seed: int) -> tuple[SceneStyle, dict[str, object]]:
    """The route's :class:`SceneStyle` under the scene knobs of ``knobs`` (the rest today's),
    and what was drawn."""
    rng = np.random.default_rng([seed, 0xD0, 0x5C])
    drawn: dict[str, object] = {}
    for k in SCENE_KNOBS:
        if k not in knobs:
            continue
        if k == "district_weights":
            drawn[k] = tuple(round(knobs[k].draw(rng), 6) for _ in SceneStyle().district_weights)
        else:
            drawn[k] = round(knobs[k].draw(rng), 6)
    return SceneStyle(**drawn), {
        k: list(x) if isinstance(x, tuple) else x for k, x in drawn.items()
    }


def draw_light(
    knobs: dict[str, Range], seed: int, traverses: tuple[str, ...]
) -> tuple[dict[str, LightStyle], dict[str, dict[str, float]]]:
    """Each traverse's :class:`LightStyle` under the light knobs of ``knobs`` (none drawn:
    no entry), and what was drawn."""
    names = [k for k in LIGHT_KNOBS if k in knobs]
    if not names:
        return {}, {}
    light, drawn = {}, {}
    for t in traverses:
        rng = np.random.default_rng([seed, 0xD0, 0x11, *t.encode()])
        drawn[t] = {k: round(knobs[k].draw(rng), 6) for k in names}
        light[t] = LightStyle(**drawn[t])
    return light, drawn


#: The scene knobs a ``city`` draws anew for every district (the others stay per route).
DISTRICT_KNOBS = (
    "setback_offset_m",
    "height_scale",
    "gap_scale",
    "tree_scale",
    "hue_deg",
    "saturation",
    "albedo_gain",
    "ground_gain",
)


def draw_district_scenes(
    scene: SceneStyle, knobs: dict[str, Range], seed: int, n: int
) -> list[SceneStyle]:
    """``n`` districts' styles: ``scene`` with the :data:`DISTRICT_KNOBS` of ``knobs`` drawn
    anew for each (district ``i`` from its own stream, so a district's look does not depend
    on how many follow it). No such knob: an empty list (every district has ``scene``)."""
    names = [k for k in DISTRICT_KNOBS if k in knobs]
    if not names:
        return []
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, 0xD0, 0x5D, i])
        out.append(replace(scene, **{k: round(knobs[k].draw(rng), 6) for k in names}))
    return out


def recolour(rgb: np.ndarray, hue_deg: float, saturation: float, gain: float) -> None:
    """In place: rotate the hue of uint8 linear-albedo pixels ``rgb`` (..., 3) by ``hue_deg``
    about the grey axis, scale their saturation (distance from grey) and their albedo, and
    clip to [0, 255]. Works in column blocks so that a long route's atlas needs little memory.
    """
    a = math.radians(hue_deg)
    c, s = math.cos(a), math.sin(a)
    k = 1.0 / 3.0  # Rodrigues' rotation about the unit grey axis (1, 1, 1) / sqrt(3)
    rot = (
        c * np.eye(3)
        + s * np.sqrt(k) * np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]], np.float64)
        + (1 - c) * k * np.ones((3, 3))
    )
    grey = np.full((3, 3), k)
    m = gain * (grey + saturation * (rot - grey))  # rotate, then scale the chroma
    mt = m.T.astype(np.float32)
    step = 4096
    for j in range(0, rgb.shape[-2], step):
        block = rgb[..., j : j + step, :]
        out = block.astype(np.float32) @ mt
        np.clip(np.rint(out), 0, 255, out=out)
        block[...] = out.astype(np.uint8)
