"""The street: road surface and markings (lanes, crossings, patches, manholes, driveways),
footpaths and verges, and the furniture planes (lamps, trees, signs, bus stops, parked cars,
hedges and fences, traffic lights).
"""

from __future__ import annotations

import cv2
import numpy as np

from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.painter import CAR_COLOURS, SIGN_COLOURS, Painter, _jitter


def paint_ground(p: Painter, world: W.World):
    rng = p.rng
    s_lo, s_hi = world.s_origin, world.s_origin + p.ncols * W.RES_M
    R = W.ROAD_HALF_M
    p.ground(s_lo, s_hi, -W.GROUND_HALF_M, W.GROUND_HALF_M, (0.3, 0.3, 0.28))  # footpath
    p.ground(s_lo, s_hi, -R, R, (0.09, 0.09, 0.09))  # asphalt
    for a, b, kind in world.districts:
        if kind in ("residential", "park"):  # grass verges
            for side in (-1, 1):
                x0, x1 = sorted((side * (R + 1.3), side * (R + 3.2)))
                p.ground(a, b, x0, x1, _jitter(rng, (0.07, 0.12, 0.04), 0.2))
        for m in np.arange(a, b, rng.uniform(1.2, 1.8)):  # footpath joints
            for side in (-1, 1):
                x0, x1 = sorted((side * (R + 0.2), side * W.GROUND_HALF_M))
                p.ground(m, m + 0.05, x0, x1, (0.22, 0.22, 0.2))
        if kind in ("commercial", "highrise"):  # double centre line, parking lane lines
            p.ground(a, b, -0.2, -0.1, (0.7, 0.7, 0.65))
            p.ground(a, b, 0.1, 0.2, (0.7, 0.7, 0.65))
            for side in (-1, 1):
                x0 = side * (R - 2.2)
                p.ground(
                    a, b, min(x0, x0 + side * 0.1), max(x0, x0 + side * 0.1), (0.65, 0.65, 0.6)
                )
        else:
            for m in np.arange(a, b, 9.0):
                p.ground(m, m + 3.0, -0.06, 0.06, (0.7, 0.7, 0.65))
    for side in (-1, 1):  # kerb
        x0, x1 = sorted((side * R, side * (R + 0.2)))
        p.ground(s_lo, s_hi, x0, x1, (0.45, 0.45, 0.42))
    # patches, manholes, driveways: the road surface differs from place to place
    s = s_lo
    while s < s_hi:
        s += rng.uniform(6, 25)
        kind = rng.integers(4)
        if kind == 0:
            x0 = rng.uniform(-R, R - 2)
            p.ground(
                s,
                s + rng.uniform(1, 6),
                x0,
                x0 + rng.uniform(0.6, 3),
                _jitter(rng, (0.07, 0.07, 0.07), 0.4),
            )
        elif kind == 1:
            x0 = rng.uniform(-R + 0.5, R - 1.5)
            p.ground(s, s + 0.7, x0, x0 + 0.7, (0.2, 0.19, 0.17))
        elif kind == 2:
            side = rng.choice([-1, 1])
            x0, x1 = sorted((side * R, side * W.GROUND_HALF_M))
            p.ground(s, s + rng.uniform(2.5, 4), x0, x1, (0.4, 0.39, 0.36))
        else:  # painted arrow / word block
            x0 = rng.choice([-R + 1.2, 0.6])
            p.ground(s, s + 2.5, x0, x0 + 1.2, (0.09, 0.09, 0.09))
            for k in range(3):
                p.ground(s + 0.8 * k, s + 0.8 * k + 0.5, x0 + 0.3, x0 + 0.9, (0.68, 0.68, 0.62))
    for c, w in world.intersections:  # cross streets: asphalt, zebras, stop lines
        p.ground(c - w / 2, c + w / 2, -W.GROUND_HALF_M, W.GROUND_HALF_M, (0.095, 0.095, 0.09))
        for edge in (c - w / 2 - 3.5, c + w / 2 + 0.5):
            for x in np.arange(-R + 0.3, R - 0.3, 1.0):
                p.ground(edge, edge + 3.0, x, x + 0.5, (0.72, 0.72, 0.68))
        p.ground(c - w / 2 - 4.2, c - w / 2 - 3.8, -R, 0.0, (0.72, 0.72, 0.68))


def tree(p: Painter, band: str, s: float):
    rng = p.rng
    r, yc = rng.uniform(1.3, 2.8), rng.uniform(3.6, 5.4)
    trunk = rng.uniform(0.2, 0.4)
    p.rect(band, s - trunk / 2, s + trunk / 2, 0.0, yc, _jitter(rng, (0.12, 0.08, 0.05), 0.3))
    n = 48
    yy, xx = np.mgrid[-1 : 1 : n * 1j, -1 : 1 : n * 1j]
    edge = (
        1.0 + 0.25 * cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 3) * 3
    )
    m = (xx**2 + (yy * 1.15) ** 2) < edge * 0.8
    leaf = _jitter(rng, (0.06, 0.13, 0.04), 0.35)
    p.mask(band, s - r, s + r, yc - r * 0.85, yc + r * 0.85, m, leaf)
    speck = m & (rng.random((n, n)) < 0.25)
    p.mask(band, s - r, s + r, yc - r * 0.85, yc + r * 0.85, speck, leaf * 1.6)


def car(p: Painter, band: str, s: float):
    rng = p.rng
    L = rng.uniform(3.9, 4.8)
    col = _jitter(rng, CAR_COLOURS[rng.integers(len(CAR_COLOURS))], 0.15)
    p.rect(band, s, s + L, 0.3, 1.0, col)
    p.rect(band, s + L * 0.22, s + L * 0.8, 1.0, 1.5, col)
    p.rect(band, s + L * 0.27, s + L * 0.75, 1.03, 1.42, (0.05, 0.06, 0.08))
    p.rect(band, s + L * 0.5, s + L * 0.52, 1.0, 1.45, col)
    for wx in (s + 0.7, s + L - 0.7):
        p.rect(band, wx - 0.33, wx + 0.33, 0.0, 0.62, (0.03, 0.03, 0.03))
        p.rect(band, wx - 0.15, wx + 0.15, 0.18, 0.45, (0.4, 0.4, 0.4))


def paint_furniture(p: Painter, world: W.World):
    """The furniture planes: lamps, then per district trees (the district's ``tree_scale`` times
    today's chance), parked cars, signs, bus stops, hedges and fences; traffic lights."""
    rng = p.rng
    for s, x, _ in world.lamps:
        band = W.side_band(int(np.sign(x)), "fur")
        p.rect(band, s - 0.09, s + 0.09, 0.0, 6.7, (0.3, 0.3, 0.3))
        p.rect(band, s - 0.4, s + 0.4, 6.45, 6.75, (0.55, 0.55, 0.5), eid=W.ID_LAMP)
    density = {
        "commercial": 0.25,
        "residential": 0.8,
        "industrial": 0.15,
        "park": 1.2,
        "highrise": 0.2,
    }
    for i, (a, b, kind) in enumerate(world.districts):
        trees = world.scene_of(i).tree_scale
        for side in (-1, 1):
            band = W.side_band(side, "fur")
            s = a + rng.uniform(0, 8)
            while s < b:
                u = rng.random()
                if u < density[kind] * 0.35 * trees:
                    tree(p, band, s)
                    s += rng.uniform(5, 12)
                elif u < 0.5 and kind in ("commercial", "residential", "highrise"):
                    car(p, band, s)
                    s += rng.uniform(5, 7)
                elif u < 0.58:
                    c = np.array(SIGN_COLOURS[rng.integers(len(SIGN_COLOURS))])
                    p.rect(band, s - 0.04, s + 0.04, 0.0, 2.9, (0.35, 0.35, 0.35))
                    w = rng.uniform(0.5, 1.0)
                    p.rect(band, s - w / 2, s + w / 2, 2.1, 2.1 + w * rng.uniform(0.6, 1.2), c)
                    p.glyphs(
                        band, s - w / 2 + 0.05, s + w / 2 - 0.05, 2.25, 2.55, (0.9, 0.9, 0.9), 3
                    )
                    s += rng.uniform(4, 10)
                elif u < 0.62:  # bus stop with a back-lit panel
                    p.rect(band, s, s + 0.08, 0.0, 2.5, (0.4, 0.4, 0.42))
                    p.rect(band, s + 3.0, s + 3.08, 0.0, 2.5, (0.4, 0.4, 0.42))
                    p.rect(band, s, s + 3.1, 2.4, 2.6, (0.4, 0.4, 0.42))
                    p.rect(
                        band,
                        s + 0.2,
                        s + 1.4,
                        0.4,
                        2.2,
                        _jitter(rng, (0.6, 0.5, 0.4), 0.4),
                        eid=W.ID_PANEL,
                    )
                    p.glyphs(band, s + 0.3, s + 1.3, 1.0, 1.5, (0.1, 0.1, 0.3), 3)
                    s += rng.uniform(6, 12)
                elif u < 0.72 and kind == "residential":  # hedge or fence
                    L = rng.uniform(4, 12)
                    if rng.random() < 0.5:
                        p.rect(
                            band,
                            s,
                            s + L,
                            0.0,
                            rng.uniform(0.9, 1.4),
                            _jitter(rng, (0.05, 0.1, 0.04), 0.3),
                        )
                    else:
                        for m in np.arange(s, s + L, 0.25):
                            p.rect(band, m, m + 0.12, 0.0, 1.1, (0.75, 0.75, 0.72))
                    s += L + rng.uniform(1, 4)
                else:
                    s += rng.uniform(3, 9)
    for c, w in world.intersections:  # traffic lights
        for side in (-1, 1):
            band = W.side_band(side, "fur")
            s = c - w / 2 - 4.5
            p.rect(band, s - 0.07, s + 0.07, 0.0, 3.4, (0.2, 0.2, 0.2))
            p.rect(band, s - 0.18, s + 0.18, 3.4, 4.4, (0.1, 0.1, 0.08))
            for k, col in enumerate(((0.6, 0.1, 0.05), (0.6, 0.45, 0.05), (0.1, 0.5, 0.2))):
                y = 4.2 - 0.3 * k
                p.rect(band, s - 0.1, s + 0.1, y - 0.1, y + 0.1, col, eid=W.ID_SIGN[0] + k)
