"""Facades of the front row (commercial, residential, industrial, high-rise) and of the far
background row (tree lines, distant blocks): windows with random emission ids (the lit subset
changes with the scenario), shop fronts, signs with lettering, awnings, doors, roller doors.
"""

from __future__ import annotations

import numpy as np

from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.painter import PALETTE, SIGN_COLOURS, Painter, _jitter


def windows(p: Painter, band, s0, s1, y0, y1, floor_h, win_w, win_h, spacing, glass, frame):
    """A grid of windows (each its own random emission id) between heights y0 and y1."""
    rng = p.rng
    n = int((s1 - s0 - 0.6) // spacing)
    if n < 1:
        return
    margin = (s1 - s0 - n * spacing) / 2
    y = y0
    while y + win_h + 0.4 <= y1:
        for k in range(n):
            a = s0 + margin + k * spacing + (spacing - win_w) / 2
            yb = y + 0.9
            p.rect(band, a - 0.1, a + win_w + 0.1, yb - 0.1, yb + win_h + 0.1, frame)
            p.rect(
                band,
                a,
                a + win_w,
                yb,
                yb + win_h,
                _jitter(rng, glass, 0.3),
                eid=int(rng.integers(*W.ID_WINDOW)),
            )
            if rng.random() < 0.3:  # blinds / curtains
                p.rect(
                    band,
                    a,
                    a + win_w,
                    yb + win_h * rng.uniform(0.4, 0.8),
                    yb + win_h,
                    _jitter(rng, (0.55, 0.5, 0.42)),
                )
        y += floor_h


def facade(p: Painter, band: str, s0: float, s1: float, h: float, kind: str):
    """A front-row building of ``kind`` (:data:`KINDS`) on ``band`` from ``s0`` to ``s1`` m
    along it, ``h`` m high: base colour, cornice, then the kind's shop fronts, windows, doors
    and signs (an unknown kind: the wall alone)."""
    rng = p.rng
    base = _jitter(rng, PALETTE[kind][rng.integers(len(PALETTE[kind]))])
    p.rect(band, s0, s1, 0.0, h, base)
    p.rect(band, s0, s1, h - 0.35, h + 0.3, base * 0.7)  # cornice / roof edge
    glass = np.array((0.05, 0.07, 0.1))
    frame = np.clip(base * 1.25, 0, 0.9)
    paint = KINDS.get(kind)
    if paint is not None:
        paint(p, band, s0, s1, h, base, glass, frame)


def _commercial(p: Painter, band, s0, s1, h, base, glass, frame) -> None:
    """Shop window, mullions, door, lettered sign, maybe an awning; windows above."""
    rng = p.rng
    shop_h = 3.6
    p.rect(band, s0 + 0.3, s1 - 0.3, 0.25, 2.8, glass * 1.2, eid=int(rng.integers(*W.ID_SHOP)))
    for m in np.arange(s0 + 0.3, s1 - 0.3, rng.uniform(1.4, 2.6)):
        p.rect(band, m, m + 0.12, 0.25, 2.8, frame)
    door = rng.uniform(s0 + 0.5, max(s0 + 0.6, s1 - 1.6))
    p.rect(band, door, door + 1.1, 0.0, 2.3, (0.08, 0.06, 0.05))
    sign = np.array(SIGN_COLOURS[rng.integers(len(SIGN_COLOURS))])
    a, b = s0 + rng.uniform(0.2, 1.0), s1 - rng.uniform(0.2, 1.0)
    p.rect(band, a, b, 2.95, 3.65, sign, eid=int(rng.integers(*W.ID_SIGN)))
    ink = (0.92, 0.92, 0.9) if sign.sum() < 1.2 else (0.05, 0.05, 0.05)
    p.glyphs(band, a + 0.2, b - 0.2, 3.05, 3.55, ink)
    if rng.random() < 0.4:  # striped awning
        c = np.array(SIGN_COLOURS[rng.integers(len(SIGN_COLOURS))])
        for k, m in enumerate(np.arange(s0, s1, 0.5)):
            p.rect(band, m, m + 0.5, 2.6, 2.95, c if k % 2 else (0.8, 0.8, 0.78))
    # the grid's random sizes are drawn in this order: floor, width, height, spacing
    windows(
        p, band, s0, s1, shop_h, h - 0.6, rng.uniform(3.0, 3.5), rng.uniform(0.9, 1.5),
        rng.uniform(1.2, 1.7), rng.uniform(2.0, 3.2), glass, frame,
    )  # fmt: skip


def _residential(p: Painter, band, s0, s1, h, base, glass, frame) -> None:
    """Tiled roof edge, windows, a door, maybe a garage door."""
    rng = p.rng
    p.rect(band, s0, s1, h - 1.0, h - 0.35, _jitter(rng, (0.25, 0.12, 0.09)))  # tiled roof edge
    windows(
        p, band, s0, s1, 0.0, h - 1.0, 2.9, rng.uniform(1.0, 1.8), rng.uniform(1.0, 1.4),
        rng.uniform(2.6, 4.0), glass, (0.8, 0.8, 0.78),
    )  # fmt: skip
    door = s0 + rng.uniform(0.5, max(0.6, (s1 - s0) - 1.5))
    p.rect(band, door, door + 0.9, 0.0, 2.1, _jitter(rng, (0.3, 0.15, 0.08), 0.3))
    if s1 - s0 > 11 and rng.random() < 0.6:  # garage door
        g = s1 - rng.uniform(3.2, 4.0)
        p.rect(band, g, g + 2.8, 0.0, 2.3, (0.75, 0.75, 0.72))
        for y in np.arange(0.3, 2.3, 0.45):
            p.rect(band, g, g + 2.8, y, y + 0.05, (0.45, 0.45, 0.42))


def _industrial(p: Painter, band, s0, s1, h, base, glass, frame) -> None:
    """Corrugated cladding, roller doors, maybe a painted company name; high windows."""
    rng = p.rng
    for m in np.arange(s0, s1, 0.6):  # corrugated cladding
        p.rect(band, m, m + 0.12, 0.0, h - 0.4, base * 0.82)
    for _ in range(int(rng.integers(1, 4))):
        a = rng.uniform(s0 + 0.5, max(s0 + 0.6, s1 - 5.0))
        p.rect(band, a, a + 4.0, 0.0, 4.2, (0.55, 0.56, 0.55))
        for y in np.arange(0.2, 4.2, 0.3):
            p.rect(band, a, a + 4.0, y, y + 0.06, (0.35, 0.36, 0.35))
    if rng.random() < 0.8:  # painted company name
        c = np.array(SIGN_COLOURS[rng.integers(len(SIGN_COLOURS))])
        a = rng.uniform(s0 + 0.5, max(s0 + 0.6, s1 - 9.0))
        b = a + min(8.0, s1 - a - 0.3)
        p.rect(band, a, b, h - 2.4, h - 0.8, c, eid=int(rng.integers(*W.ID_SIGN)))
        p.glyphs(band, a + 0.3, b - 0.3, h - 2.2, h - 1.0, (0.9, 0.9, 0.88))
    windows(p, band, s0, s1, 4.8, h - 0.6, 10.0, 2.5, 0.8, 4.0, glass, frame)


def _highrise(p: Painter, band, s0, s1, h, base, glass, frame) -> None:
    """Floors of windows over a glazed lobby."""
    rng = p.rng
    windows(
        p, band, s0, s1, 0.5, h - 0.3, rng.uniform(3.2, 3.6), rng.uniform(1.4, 2.2),
        rng.uniform(1.8, 2.4), rng.uniform(1.8, 2.6), glass, frame,
    )  # fmt: skip
    p.rect(band, s0 + 0.5, s1 - 0.5, 0.0, 3.2, glass * 1.5, eid=int(rng.integers(*W.ID_SHOP)))


#: The front-row kinds and what paints each over its wall.
KINDS = {
    "commercial": _commercial,
    "residential": _residential,
    "industrial": _industrial,
    "highrise": _highrise,
}


def background(p: Painter, band: str, s0: float, s1: float, h: float, kind: str):
    rng = p.rng
    if kind == "trees":
        p.rect(band, s0, s1, 0.0, h * 0.6, _jitter(rng, (0.05, 0.09, 0.04), 0.3))
        # bumpy crown line: columns of random height
        for a in np.arange(s0, s1, 1.5):
            p.rect(
                band,
                a,
                a + 1.6,
                h * 0.55,
                h * rng.uniform(0.75, 1.0),
                _jitter(rng, (0.06, 0.1, 0.04), 0.3),
            )
    else:
        base = _jitter(rng, PALETTE["highrise"][rng.integers(4)])
        p.rect(band, s0, s1, 0.0, h, base * 0.9)
        windows(p, band, s0, s1, 0.0, h - 0.5, 3.4, 1.4, 1.6, 2.8, (0.06, 0.07, 0.09), base)
