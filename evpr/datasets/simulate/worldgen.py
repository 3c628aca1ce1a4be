"""Generate a route's street world: :mod:`.world` plans it, :mod:`.textures` paints it.

Kept apart from both so that neither imports the other (the painters read the plan's types).
"""

from __future__ import annotations

import logging

import numpy as np

from evpr.datasets.simulate import textures
from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.ranges import Range
from evpr.datasets.simulate.scene import SceneStyle, draw_district_scenes

log = logging.getLogger(__name__)


def build_world(
    length_m: float,
    seed: int,
    scene: SceneStyle = SceneStyle(),
    district_ranges: dict[str, Range] | None = None,
) -> W.World:
    """Generate the world of a route of ``length_m`` metres, deterministically from ``seed``,
    in the street grammar and materials of ``scene`` (today's by default); with
    ``district_ranges`` (a ``city``), the district knobs among them are drawn anew for every
    district (:func:`~evpr.datasets.simulate.scene.draw_district_scenes`).

    Memory is about 0.2 GB per km of route (the atlases, uint8).
    """
    rng = np.random.default_rng([seed, 0x57EE7])
    s_lo, s_hi = -W.BACK_M, float(length_m) + W.FAR_M
    districts = W.plan_districts(rng, s_lo, s_hi, scene)
    by_district = draw_district_scenes(scene, district_ranges or {}, seed, len(districts))
    inter = W.plan_intersections(rng, s_lo, s_hi, scene.cross_street_spacing_scale)
    rows = {}
    for side in (-1, 1):
        rows[(side, "front")] = W.plan_front_row(
            rng, s_lo, s_hi, districts, inter, by_district or [scene] * len(districts)
        )
        rows[(side, "bg")] = W.plan_bg_row(rng, s_lo, s_hi, scene.bg_tree_share)
    lamps = W.plan_lamps(rng, s_lo, s_hi, scene.lamp_spacing_scale)
    bands, n_atlas, n_fur = W.band_layout()
    width = int(np.ceil((s_hi - s_lo) / W.RES_M)) + 2
    world = W.World(
        length_m=float(length_m),
        s_origin=s_lo,
        atlas_rgb=np.zeros((n_atlas, width, 3), np.uint8),
        atlas_y=np.zeros((n_atlas, width), np.uint8),
        atlas_id=np.zeros((n_atlas, width), np.uint8),
        fur_rgba=np.zeros((n_fur, width, 4), np.uint8),
        fur_ya=np.zeros((n_fur, width, 2), np.uint8),
        fur_id=np.zeros((n_fur, width), np.uint8),
        bands=bands,
        rows=rows,
        lamps=lamps,
        intersections=inter,
        districts=districts,
        scene=scene,
        district_scenes=by_district,
    )
    textures.paint_world(world, np.random.default_rng([seed, 0x7E47]))
    log.debug(
        "world: %.0f m, %d districts, %d cross streets, %d lamps, atlas %s",
        length_m,
        len(districts),
        len(inter),
        len(lamps),
        world.atlas_rgb.shape,
    )
    return world
