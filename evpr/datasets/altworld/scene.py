"""The other world's city: a winding street of box buildings, as textured 3D quads.

Built in another way from :mod:`evpr.datasets.simulate` on purpose (issue #34: a second,
independent world, for validation only): the street turns (the simulator's stays straight),
street width and building heights vary block by block, buildings are boxes with return
walls, and the facades are painted here from their own grammar (floors, bays, shop fronts,
cladding noise), not from the simulator's atlases.

Coordinates are metres in a local frame: ``x`` east, ``y`` north, ``z`` up. A :class:`Quad` is
a planar rectangle ``origin + u * edge_u + v * edge_v`` (``u, v`` in 0..1) with a texture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Texels per metre of every texture.
TEXELS_PER_M = 16
#: The road's half width, metres, and the kerb-to-facade setbacks drawn per block.
ROAD_HALF_M = 4.5
SETBACK_M = (2.0, 7.0)


@dataclass(frozen=True)
class Quad:
    """A textured planar rectangle: corners ``origin``, ``origin + edge_u``, ``origin + edge_v``.

    Attributes:
        origin, edge_u, edge_v: float64 (3,) metres.
        albedo: uint8 (h, w, 3) RGB texture (row 0 at ``v = 1``: the top of a wall).
        glow: uint8 (h, w) emissive texture (lit windows at night), or None.
        normal: float64 (3,) the outward unit normal.
    """

    origin: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray
    albedo: np.ndarray
    glow: np.ndarray | None
    normal: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return self.origin + 0.5 * (self.edge_u + self.edge_v)


@dataclass(frozen=True)
class Street:
    """The path the car drives (``xy`` (N, 2) every metre, ``heading`` (N,) radians, east = 0,
    anticlockwise), the quads around it, and the street lamps (``lamps`` (L, 3) metres)."""

    xy: np.ndarray
    heading: np.ndarray
    quads: list[Quad]
    lamps: np.ndarray

    @property
    def length_m(self) -> float:
        return float(len(self.xy) - 1)

    def pose(self, s: float) -> tuple[np.ndarray, float]:
        """Position (2,) and heading (rad) at ``s`` metres along the path (interpolated)."""
        s = float(np.clip(s, 0, self.length_m))
        i = min(int(s), len(self.xy) - 2)
        f = s - i
        xy = self.xy[i] * (1 - f) + self.xy[i + 1] * f
        dh = math.remainder(self.heading[i + 1] - self.heading[i], 2 * math.pi)
        return xy, float(self.heading[i] + f * dh)


def winding_path(length_m: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(xy (N, 2), heading (N,))`` every metre: straight runs and gentle bends (radius
    >= 60 m), so the street turns but never doubles back within a block."""
    n = int(math.ceil(length_m)) + 1
    curvature = np.zeros(n)
    s = 0
    while s < n:
        run = int(rng.uniform(40, 160))
        if rng.random() < 0.5:
            curvature[s : s + run] = rng.uniform(-1 / 60, 1 / 60)
        s += run
    curvature = np.convolve(curvature, np.ones(15) / 15, mode="same")  # no kinks
    heading = rng.uniform(0, 2 * math.pi) + np.cumsum(curvature)
    step = np.stack([np.cos(heading), np.sin(heading)], 1)
    xy = np.vstack([[0.0, 0.0], np.cumsum(step[:-1], 0)])
    return xy, heading


def _noise(h: int, w: int, scale: int, rng: np.random.Generator) -> np.ndarray:
    """float32 (h, w) smooth value noise in about -1..1 (a coarse grid, resized)."""
    g = rng.normal(0, 1, (max(2, h // scale), max(2, w // scale))).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def facade_texture(
    width_m: float, height_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``(albedo (h, w, 3) uint8, glow (h, w) uint8)`` of one building front: cladding of one
    colour with noise, floors 3-4 m high split into bays with windows, and, for some, a glazed
    shop front with a coloured sign band at street level. ``glow`` marks the windows lit at
    night (a random third of them)."""
    w, h = max(8, int(width_m * TEXELS_PER_M)), max(8, int(height_m * TEXELS_PER_M))
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(20, 140), rng.integers(90, 230)]]])
    base = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
    tex = base * (1 + 0.12 * _noise(h, w, 24, rng))[..., None]
    tex *= (1 + 0.05 * _noise(h, w, 3, rng))[..., None]
    glow = np.zeros((h, w), np.uint8)
    floor_m, bay_m = rng.uniform(3.0, 4.0), rng.uniform(1.6, 3.4)
    win_w, win_h = rng.uniform(0.35, 0.75), rng.uniform(0.4, 0.7)
    glass = np.float32(rng.uniform(20, 70, 3))
    shop = rng.random() < 0.5
    floors = int(height_m // floor_m)
    for f in range(1 if shop else 0, floors):
        y1 = h - int(f * floor_m * TEXELS_PER_M) - int(0.25 * floor_m * TEXELS_PER_M)
        y0 = y1 - int(win_h * floor_m * TEXELS_PER_M)
        for b in range(int(width_m // bay_m)):
            x0 = int((b + (1 - win_w) / 2) * bay_m * TEXELS_PER_M)
            x1 = x0 + int(win_w * bay_m * TEXELS_PER_M)
            tex[max(y0, 0) : max(y1, 0), x0:x1] = glass
            if rng.random() < 1 / 3:
                glow[max(y0, 0) : max(y1, 0), x0:x1] = 255
    if shop:
        y0 = h - int(floor_m * TEXELS_PER_M)
        tex[y0 + int(0.3 * TEXELS_PER_M) :, :] = glass * 1.3
        sign = cv2.cvtColor(np.uint8([[[rng.integers(0, 180), 200, 220]]]), cv2.COLOR_HSV2RGB)
        tex[y0 : y0 + int(0.6 * TEXELS_PER_M), :] = sign[0, 0]
        glow[y0 + int(0.3 * TEXELS_PER_M) :, :] = 200
    return np.clip(tex, 0, 255).astype(np.uint8), glow


def ground_texture(length_m: float, half_m: float, road: bool, rng: np.random.Generator):
    """(h, w, 3) uint8: asphalt with a dashed centre line (``road``), or paving slabs."""
    w, h = int(half_m * 2 * TEXELS_PER_M), int(length_m * TEXELS_PER_M)
    if road:
        tex = 70 + 10 * _noise(h, w, 6, rng)
        c = w // 2
        for y in range(0, h, int(6 * TEXELS_PER_M)):
            tex[y : y + int(3 * TEXELS_PER_M), c - 2 : c + 2] = 230
    else:
        tex = 150 + 12 * _noise(h, w, 8, rng)
        tex[:: int(0.8 * TEXELS_PER_M), :] -= 40
        tex[:, :: int(0.8 * TEXELS_PER_M)] -= 40
    return np.repeat(np.clip(tex, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _wall(p0, p1, height, albedo, glow, outward) -> Quad:
    """A vertical quad from ground points ``p0`` to ``p1`` (2,), ``height`` metres high."""
    a = np.array([p0[0], p0[1], 0.0])
    b = np.array([p1[0], p1[1], 0.0])
    n = np.array([outward[0], outward[1], 0.0])
    return Quad(a, b - a, np.array([0.0, 0.0, height]), albedo, glow, n / np.linalg.norm(n))


def build_street(length_m: float, seed: int) -> Street:
    """The street of ``seed``: its path, the ground and the buildings both sides, the lamps."""
    rng = np.random.default_rng([seed, 0xA17])
    xy, heading = winding_path(length_m, rng)
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)  # left of the path
    quads: list[Quad] = []
    step = 8
    for s in range(0, len(xy) - step, step):  # the road and the pavements, 8 m at a time
        e = s + step
        for lo, hi, road in (
            (-ROAD_HALF_M, ROAD_HALF_M, True),
            (ROAD_HALF_M, ROAD_HALF_M + 8, False),
            (-ROAD_HALF_M - 8, -ROAD_HALF_M, False),
        ):
            a = np.r_[xy[s] + normal[s] * lo, 0.0]
            b = np.r_[xy[s] + normal[s] * hi, 0.0]
            c = np.r_[xy[e] + normal[e] * lo, 0.0]
            tex = ground_texture(step, (hi - lo) / 2, road, rng)
            quads.append(Quad(a, b - a, c - a, tex, None, np.array([0.0, 0.0, 1.0])))
    for side in (1, -1):
        s = float(rng.uniform(0, 10))
        prev = None
        while s < len(xy) - 2:
            e = min(s + rng.uniform(8, 30), len(xy) - 1.0)
            off = side * (ROAD_HALF_M + rng.uniform(*SETBACK_M))
            height = rng.uniform(6, 28)
            i, j = int(s), int(e)
            p0, p1 = xy[i] + normal[i] * off, xy[j] + normal[j] * off
            albedo, glow = facade_texture(float(np.linalg.norm(p1 - p0)), height, rng)
            a, b = (p1, p0) if side > 0 else (p0, p1)  # u runs left to right seen from the road
            quads.append(_wall(a, b, height, albedo, glow, -side * normal[i]))
            if prev is not None:  # the return wall between two setbacks
                q0, q1 = prev, p0
                tex, _ = facade_texture(max(0.5, float(np.linalg.norm(q1 - q0))), height, rng)
                quads.append(_wall(q0, q1, height, tex, None, -heading_vec(heading[i])))
            prev, s = p1, e + rng.uniform(0, 3)
    lamp_s = np.arange(rng.uniform(0, 20), len(xy) - 1, 25.0).astype(int)
    sides = np.where(np.arange(len(lamp_s)) % 2 == 0, 1.0, -1.0)[:, None]
    lamps = np.c_[
        xy[lamp_s] + normal[lamp_s] * sides * (ROAD_HALF_M + 0.5), np.full(len(lamp_s), 6.0)
    ]
    return Street(xy, heading, quads, lamps)


def heading_vec(h: float) -> np.ndarray:
    return np.array([math.cos(h), math.sin(h)])
