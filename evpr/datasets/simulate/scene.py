"""The scene of a route as knobs: what ``--randomise scene`` and ``city`` draw (the light:
:mod:`.light`).

A :class:`SceneStyle` is one route's street grammar and materials (drawn per route: one city's
look; in a ``city`` some per district): the mix and length of its districts, how far the
facades stand from the road, how tall and how far apart the buildings are, how often cross
streets, lamps, trees and moving cars come, and the colour, brightness and grain of its
surfaces. Its defaults are today's world, value for value, and leave every draw of the world's
random streams where it was: a plain route is the same bytes as before the knobs existed
(docs/simulator.md, "Domain randomisation").

Domain randomisation of the scene follows Tobin et al. (IROS 2017) and Tremblay et al. (CVPRW
2018): a real street should look like one more draw of the family trained on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from evpr.datasets.simulate.ranges import Range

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


#: The knobs of the scene (per route), by field name.
SCENE_KNOBS = tuple(f.name for f in fields(SceneStyle))


#: The ranges of the scene knobs of the ``scene`` and ``city`` presets (today's values inside
#: every range).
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
