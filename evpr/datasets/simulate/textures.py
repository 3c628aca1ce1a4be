"""Painting the world's texture atlas: facades, ground markings and street furniture.

Everything is drawn as axis-aligned rectangles and small masks in world units (metres) into
the bands of :class:`~evpr.datasets.simulate.world.World`, then modulated by a tiled noise
(brick, concrete, asphalt grain). Albedos are linear reflectances in [0, 1] stored x 255.
Windows, shop fronts, signs, panels and lamp heads get emission ids (``world.ID_*``) that
:mod:`.illumination` lights per scenario.
"""

from __future__ import annotations

import cv2
import numpy as np

from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.facades import background, facade
from evpr.datasets.simulate.painter import Painter
from evpr.datasets.simulate.scene import recolour
from evpr.datasets.simulate.street import paint_furniture, paint_ground


def _noise_tile(rng: np.random.Generator, n: int = 1024) -> np.ndarray:
    """Zero-mean, unit-variance float32 noise with fine and coarse grain, (n, n)."""
    fine = rng.standard_normal((n, n)).astype(np.float32)
    coarse = cv2.GaussianBlur(
        rng.standard_normal((n, n)).astype(np.float32), (0, 0), 6, borderType=cv2.BORDER_REFLECT
    )
    t = fine * 0.6 + coarse / (coarse.std() + 1e-6) * 0.8
    return t / t.std()


def _modulate(img: np.ndarray, rows: slice, tile: np.ndarray, amp: float) -> None:
    """In place: img[rows] *= 1 + amp * tiled noise (uint8 saturating arithmetic)."""
    block = img[rows]
    h, w = block.shape[:2]
    T = tile.shape[1]
    f = np.clip(128.0 * (1.0 + amp * tile), 0, 255).astype(np.uint8)
    f = np.tile(f, (-(-h // tile.shape[0]), 1))[:h]
    if block.ndim == 3:
        f = cv2.merge([f] * block.shape[2])
    for c in range(0, w, T):
        cw = min(T, w - c)
        block[:, c : c + cw] = cv2.multiply(
            np.ascontiguousarray(block[:, c : c + cw]), f[:, :cw], scale=1 / 128
        )


def _apply_materials(p: Painter, world: W.World) -> None:
    """In place: each district's colour change on the facade and background bands and its
    gain on the ground band, over the district's atlas columns (:meth:`Painter.cols`; the
    last district reaches the atlas's edge; nothing at today's values)."""
    n = len(world.districts)
    for i, (a, b, _) in enumerate(world.districts):
        sc = world.scene_of(i)
        c0, c1 = p.cols(a, b)
        c1 = p.ncols if i == n - 1 else c1
        for names, change in (
            (("fac_l", "fac_r", "bg_l", "bg_r"), (sc.hue_deg, sc.saturation, sc.albedo_gain)),
            (("ground",), (0.0, 1.0, sc.ground_gain)),
        ):
            if change == (0.0, 1.0, 1.0):
                continue
            for name in names:
                band = world.bands[name]
                recolour(world.atlas_rgb[band.row0 : band.row0 + band.rows, c0:c1], *change)


def paint_world(world: W.World, rng: np.random.Generator) -> None:
    """Draw every surface of ``world`` into its atlases (in place), in the materials of
    ``world.scene``: its grain, the facades' and background's colour, the ground's albedo."""
    p = Painter(world, rng)
    paint_ground(p, world)
    for (side, row), br in world.rows.items():
        band = W.side_band(side, br.band)
        for k in range(len(br)):
            if row == "front":
                facade(p, band, br.s0[k], br.s1[k], br.h[k], br.style[k])
            else:
                background(p, band, br.s0[k], br.s1[k], br.h[k], br.style[k])
    paint_furniture(p, world)
    tile = _noise_tile(rng)
    grain = world.scene.grain_scale
    for name, amp in (
        ("fac_l", 0.07),
        ("fac_r", 0.07),
        ("bg_l", 0.05),
        ("bg_r", 0.05),
        ("ground", 0.07),
    ):
        b = world.bands[name]
        _modulate(world.atlas_rgb, slice(b.row0, b.row0 + b.rows), tile, amp * grain)
    rgb = world.fur_rgba[..., :3].copy()
    _modulate(rgb, slice(0, rgb.shape[0]), tile, 0.08 * grain)
    world.fur_rgba[..., :3] = rgb
    _apply_materials(p, world)
    world.atlas_y[:] = cv2.cvtColor(world.atlas_rgb, cv2.COLOR_RGB2GRAY)
    world.fur_ya[..., 0] = cv2.cvtColor(
        np.ascontiguousarray(world.fur_rgba[..., :3]), cv2.COLOR_RGB2GRAY
    )
    world.fur_ya[..., 1] = world.fur_rgba[..., 3]
