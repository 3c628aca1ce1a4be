"""Moving vehicles: flat box faces across the road, drawn over a render.

A car ahead shows its back, an oncoming car its front; both are planes ``s = const`` at the
vehicle's position at the pose's time, lit by the irradiance of the road under them (and at
night by the car's own low beams), with a dark window band, a bumper in shadow and, when
lamps or headlights are on, tail or head lights. Each vehicle is drawn only inside the
rectangle of pixels it can cover (its columns from its width, its rows from its height at the
nearest and farthest of those columns), which is a small part of the image.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evpr.datasets.simulate import illumination as IL
from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.geometry import Geometry, Pose

_LUM = np.array([0.299, 0.587, 0.114], np.float32)
_F = np.float32
MAX_RANGE_M = 120.0  # vehicles farther ahead than this are not drawn


@dataclass(frozen=True)
class Vehicle:
    """A moving vehicle: a box face across the road (the back of a car ahead, or the front of
    an oncoming one). ``s0`` metres at t = 0, speed ``v`` m/s (+ with us), lateral centre ``x``."""

    s0: float
    v: float
    x: float
    width: float
    height: float
    rgb: tuple[float, float, float]

    def s_at(self, t_us: int) -> float:
        return self.s0 + self.v * t_us * 1e-6


def _window(b: np.ndarray, t: np.ndarray, uc: np.ndarray, h: float, height: float):
    """Rows and columns (two slices) that can hold the face: columns with ``0 <= uc <= 1``,
    rows whose ray meets the face between 0.12 and 1 of its height; one pixel of margin."""
    cols = np.flatnonzero((uc >= 0) & (uc <= 1))
    if cols.size == 0:
        return None
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    tw = t[c0:c1]
    b_lo = (h - height) / float(tw.max())  # top of the face (b grows downwards)
    b_hi = (h - 0.12 * height) / float(tw.min())
    bc = b[:, 0]
    r0 = max(int(np.searchsorted(bc, b_lo)) - 1, 0)
    r1 = min(int(np.searchsorted(bc, b_hi, side="right")) + 1, bc.size)
    if r1 <= r0:
        return None
    return slice(r0, r1), slice(c0, c1)


#: The renderer's low beams: ``(scenario, b_rows, depth, columns) -> irradiance or None``.
Headlights = Callable[..., "np.ndarray | None"]


def draw_vehicles(
    L: list,
    poses: list[Pose],
    lit: IL.Lighting,
    g: Geometry,
    vehicles,
    color: bool,
    world: W.World,
    height: int,
    headlights: Headlights,
) -> None:
    """Draw ``vehicles`` into the radiance planes ``L`` (N*H, W) of ``poses`` (in place).

    ``world`` and ``height`` (image rows H) are the renderer's, ``headlights`` its low beams
    (``Renderer._headlights``), passed in so that this module does not import the renderer,
    which imports it.
    """
    sc = lit.scenario
    H = height
    for n, pose in enumerate(poses):
        b, fwd, lat = g.b[n], g.fwd[n], g.lat[n]
        for v in vehicles:
            sv = v.s_at(pose.t_us)
            if not (pose.s + 2.0 < sv < pose.s + MAX_RANGE_M):
                continue
            t = (sv - pose.s) / np.maximum(fwd, 1e-6)  # (W,)
            uc = (pose.x + t * lat - (v.x - v.width / 2)) / v.width  # 0..1 across the face
            win = _window(b, t, uc, pose.h, v.height)
            if win is None:
                continue
            rs, cs = win
            tf = t[cs].astype(_F)[None, :]
            ucw = uc[cs]
            vc = (pose.h - b[rs] * tf) / _F(v.height)
            gt = g.t[n * H + rs.start : n * H + rs.stop, cs]
            m = ((ucw >= 0) & (ucw <= 1))[None, :] & (vc >= 0.12) & (vc <= 1) & (tf < gt)
            if not m.any():
                continue
            j = int(np.clip((sv - world.s_origin) / (W.RES_M * IL.COARSE), 0, lit.irr.shape[1] - 1))
            gi = (world.bands["ground"].row0 + int((v.x + W.GROUND_HALF_M) / W.RES_M)) // IL.COARSE
            e = lit.irr[gi, j] * 0.7
            uu = np.broadcast_to(ucw[None, :], m.shape)[m]
            vv = vc[m]
            alb = np.tile(np.array(v.rgb, _F), (len(uu), 1))
            alb[(vv > 0.6) & (vv < 0.92) & (uu > 0.08) & (uu < 0.92)] = (0.04, 0.05, 0.06)
            alb[vv < 0.25] *= 0.3  # bumper, shadow underneath
            td = np.broadcast_to(t[cs][None, :], m.shape)[m].astype(_F)
            eh = headlights(sc, b[rs], np.broadcast_to(tf, m.shape), cs)
            rad = alb * (e + (eh[m][:, None] if eh is not None else 0))
            lamp = (vv > 0.4) & (vv < 0.55) & ((uu < 0.16) | (uu > 0.84))
            if sc.lamps > 0 or sc.headlights > 0:
                rad[lamp] = (2500.0, 300.0, 200.0) if v.v > 0 else (8000.0, 7500.0, 6500.0)
            if math.isfinite(sc.haze_m):
                tr = np.exp(-td / sc.haze_m)[:, None]
                rad = rad * tr + sc.horizon * np.array(sc.horizon_rgb, _F) * (1 - tr)
            for c, p in enumerate(L):
                p[n * H + rs.start : n * H + rs.stop, cs][m] = rad[:, c] if color else rad @ _LUM
