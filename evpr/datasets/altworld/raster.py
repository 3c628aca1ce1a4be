"""Rasterising the other world: each textured quad warped into the image by its homography.

Not the simulator's ray caster (:mod:`evpr.datasets.simulate.render`): every visible quad of
the :class:`~evpr.datasets.altworld.scene.Street` is clipped to the space in front of the
camera, projected, and its texture warped in by ``cv2.warpPerspective`` with the exact
plane-to-image homography ``H = K [R e_u | -R e_v | R (o + e_v - c)]``; the ground is drawn
first, then the walls far to near (the painter's algorithm). Shading is Lambertian under one
sun plus an ambient term, with emissive windows and lamps at night.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from evpr.datasets.altworld.scene import Quad, Street

NEAR_M = 0.3
FAR_M = 160.0
WARM = np.float32([1.0, 0.85, 0.6])  # the colour of lit windows and lamps


@dataclass(frozen=True)
class Light:
    """One traverse's light: ambient and sun strength, the sun's direction (degrees), the
    sky's colours (RGB, 0..1), a colour tint of everything lit, and the night's emitters."""

    ambient: float
    sun: float
    sun_elev_deg: float
    sun_az_deg: float
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    glow: float = 0.0
    lamp: float = 0.0

    def sun_dir(self) -> np.ndarray:
        e, a = math.radians(self.sun_elev_deg), math.radians(self.sun_az_deg)
        return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


@dataclass(frozen=True)
class View:
    """A pinhole camera ``width`` x ``height`` with horizontal field of view ``hfov_deg``,
    ``height_m`` above the road."""

    width: int
    height: int
    hfov_deg: float
    height_m: float = 1.45

    def k(self) -> np.ndarray:
        f = (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])


def camera_frame(xy: np.ndarray, heading: float, view: View) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3, 3), c (3,))``: world-to-camera rotation (x right, y down, z forward) and centre."""
    f = np.array([math.cos(heading), math.sin(heading), 0.0])
    r = np.array([math.sin(heading), -math.cos(heading), 0.0])
    return np.stack([r, [0.0, 0.0, -1.0], f]), np.array([xy[0], xy[1], view.height_m])


def _clip_front(pts: np.ndarray) -> np.ndarray:
    """The polygon (N, 3) (camera coordinates) cut to ``z >= NEAR_M`` (Sutherland-Hodgman)."""
    out = []
    for a, b in zip(pts, np.roll(pts, -1, axis=0), strict=True):
        ina, inb = a[2] >= NEAR_M, b[2] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _draw_quad(img, q: Quad, R, c, K, gain: np.ndarray, glow: np.ndarray | None) -> None:
    """Warp ``q``'s albedo into ``img`` in place, times ``gain`` (3,), plus its glow times
    ``glow`` (3,) where given."""
    corners = np.array([q.origin, q.origin + q.edge_u, q.origin + q.edge_u + q.edge_v,
                        q.origin + q.edge_v])  # fmt: skip
    cam = (corners - c) @ R.T
    poly = _clip_front(cam)
    if len(poly) < 3:
        return
    uv = poly @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    h, w = img.shape[:2]
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return
    th, tw = q.albedo.shape[:2]
    m = np.stack([R @ q.edge_u / tw, -(R @ q.edge_v) / th, R @ (q.origin + q.edge_v - c)], 1)
    H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ K @ m
    bw, bh = x1 - x0, y1 - y0

    def warp(tex: np.ndarray) -> np.ndarray:
        return cv2.warpPerspective(tex, H, (bw, bh), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)  # fmt: skip

    mask = np.zeros((bh, bw), np.uint8)
    cv2.fillPoly(mask, [np.round((uv - [x0, y0]) * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    sel = mask.astype(bool)
    colour = warp(q.albedo)[sel].astype(np.float32) * (gain / 255)
    if glow is not None and q.glow is not None:
        colour += warp(q.glow)[sel][:, None].astype(np.float32) * (glow / 255)
    img[y0:y1, x0:x1][sel] = colour


def _sky(view: View, light: Light) -> np.ndarray:
    h, w = view.height, view.width
    t = np.clip(1 - np.arange(h, dtype=np.float32) / (h / 2), 0, 1)[:, None, None]
    top, hor = np.float32(light.sky_top), np.float32(light.sky_horizon)
    sky = hor + t * (top - hor)
    img = np.broadcast_to(sky, (h, w, 3)).copy()
    img[h // 2 :] = np.float32(light.ambient * 0.3)  # the ground far away, under the horizon
    return img


def render(street: Street, xy: np.ndarray, heading: float, view: View, light: Light):
    """float32 (H, W, 3) linear RGB radiance (about 0..1.5) of the view from ``xy`` (2,)
    looking along ``heading`` (radians)."""
    R, c = camera_frame(xy, heading, view)
    K = view.k()
    img = _sky(view, light)
    sun = light.sun_dir()
    tint = np.float32(light.tint)
    near = []
    for q in street.quads:
        d = float(np.linalg.norm(q.centre[:2] - c[:2]))
        reach = 0.5 * float(np.linalg.norm(q.edge_u) + np.linalg.norm(q.edge_v))
        if d - reach > FAR_M or ((q.centre - c) @ R[2]) < -reach:
            continue
        near.append((q.normal[2] > 0.5, d, q))
    for _, _, q in sorted(near, key=lambda t: (not t[0], -t[1])):  # ground first, far to near
        lit = light.ambient + light.sun * max(0.0, float(q.normal @ sun))
        glow = np.float32(light.glow) * WARM if light.glow > 0 else None
        _draw_quad(img, q, R, c, K, tint * np.float32(lit), glow)
    _lamps(img, street, R, c, K, light)
    return img


def _lamps(img, street: Street, R, c, K, light: Light) -> None:
    """Poles (dark lines) and, at night, their lamps' glow."""
    for lamp in street.lamps:
        top, foot = (lamp - c) @ R.T, (lamp * [1, 1, 0] - c) @ R.T
        if top[2] < 1.0 or top[2] > FAR_M:
            continue
        a, b = (K @ top)[:2] / top[2], (K @ foot)[:2] / foot[2]
        width = max(1, int(round(K[0, 0] * 0.15 / top[2])))
        pole = float(light.ambient * 0.2)
        cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), (pole, pole, pole), width)
        if light.lamp > 0:
            r = max(1, int(round(K[0, 0] * 0.4 / top[2])))
            cv2.circle(
                img, tuple(int(v) for v in a), r, tuple(float(v) for v in light.lamp * WARM), -1
            )
