"""One sample of the other world: an event burst, an APS frame, an RGB frame and GPS.

The cameras are simple on purpose, and unlike the simulator's: exposure scales the frame's
mean to a target (capped gain, so night stays dark), then Gaussian noise growing with the
gain, a gamma of 1/2.2 and 8 bits. Each traverse drives at its own speed and lateral offset,
and samples every place within +-1 m.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from evpr.datasets.altworld.events import EventCamera, EventModel
from evpr.datasets.altworld.raster import Light, View, render
from evpr.datasets.altworld.scene import build_street

#: One light per traverse (RGB colours 0..1; sun azimuth in degrees from east).
LIGHTS = {
    "daytime": Light(0.45, 0.75, 50, 30, (0.35, 0.55, 0.9), (0.75, 0.85, 0.95)),
    "sunset1": Light(0.22, 0.6, 7, 200, (0.3, 0.3, 0.5), (1.0, 0.6, 0.35), (1.0, 0.75, 0.5)),
    "morning": Light(0.55, 0.08, 30, 90, (0.7, 0.72, 0.75), (0.85, 0.86, 0.88), (0.95, 0.97, 1.0)),
    "sunrise": Light(0.28, 0.5, 12, 80, (0.45, 0.5, 0.7), (0.95, 0.75, 0.55), (1.0, 0.85, 0.7)),
    "night": Light(0.012, 0.0, -20, 0, (0.01, 0.01, 0.03), (0.04, 0.035, 0.05), glow=0.9, lamp=3.0),
}
WINDOW_US = 25_000
#: Renders per second driving the event camera.
EVENT_RATE_HZ = 400
#: The map's origin (Melbourne): another city than the simulator's.
ORIGIN = (-37.8136, 144.9631)
M_PER_DEG = 111_195.0


class SampleMaker:
    """Renders the samples of one street (``seed``, ``length_m`` metres)."""

    SENSOR = (346, 260)
    RGB = (640, 480)

    def __init__(self, seed: int, length_m: float):
        self.seed, self.length_m = seed, float(length_m)
        self.street = build_street(length_m, seed)
        self.ev_view = View(*self.SENSOR, 66.0)
        self.rgb_view = View(*self.RGB, 78.0, height_m=1.5)
        self.events = EventCamera(*self.SENSOR, EventModel(), seed=seed)

    def _drive(self, ti: int) -> tuple[float, float]:
        """(speed m/s, lateral offset m) of traverse ``ti``."""
        rng = np.random.default_rng([self.seed, 0xD1, ti])
        return float(rng.uniform(8, 12)), float(rng.uniform(-0.4, 0.4) - 2.0)

    def pose(self, s: float, lateral: float, t_us: float) -> tuple[np.ndarray, float]:
        """Camera position and heading at ``s`` (with a little sway over time)."""
        xy, h = self.street.pose(s)
        sway = 0.01 * math.sin(2 * math.pi * 0.7 * t_us * 1e-6)
        left = np.array([-math.sin(h), math.cos(h)])
        return xy + left * lateral, h + sway

    def sample(self, traverse: str, ti: int, k: int, s_place: float) -> dict:
        """The visit of place ``k`` (``s_place`` metres along the street) in ``traverse``."""
        rng = np.random.default_rng([self.seed, ti, k, 0xA5])
        speed, lateral = self._drive(ti)
        light = LIGHTS[traverse]
        s = s_place + rng.uniform(-1.0, 1.0)
        t_us = int(1_000_000 + s / speed * 1e6)
        n = int(math.ceil(WINDOW_US * 1e-6 * EVENT_RATE_HZ))
        frames = []
        for i in range(n + 1):
            t = t_us - WINDOW_US + i * WINDOW_US // n
            xy, h = self.pose(s - (t_us - t) * 1e-6 * speed, lateral, t)
            L = render(self.street, xy, h, self.ev_view, light)
            frames.append((t, cv2.cvtColor(L, cv2.COLOR_RGB2GRAY)))
        events = self.events.burst(frames, rng)
        aps = _expose(cv2.cvtColor(frames[-1][1], cv2.COLOR_GRAY2RGB), rng, 0.04, 8.0)
        xy, h = self.pose(s, lateral, t_us)
        rgb = _expose(render(self.street, xy, h, self.rgb_view, light), rng, 0.015, 30.0)
        gps = self.street.pose(s)[0] + rng.normal(0, 1.0, 2)
        lat = ORIGIN[0] + gps[1] / M_PER_DEG
        lon = ORIGIN[1] + gps[0] / (M_PER_DEG * math.cos(math.radians(ORIGIN[0])))
        aps = cv2.cvtColor(aps, cv2.COLOR_BGR2GRAY)
        return {"t_us": t_us, "lat": lat, "lon": lon, "events": events, "rgb": rgb, "aps": aps}


def _expose(L: np.ndarray, rng: np.random.Generator, noise: float, gain_max: float):
    """uint8 BGR of linear RGB ``L``: its mean scaled to 0.18 (gain at most ``gain_max``),
    noise ``noise * gain`` (plus shot-like noise), gamma 1/2.2."""
    gain = float(np.clip(0.18 / max(float(L.mean()), 1e-6), 0.2, gain_max))
    x = L * np.float32(gain)
    x += rng.normal(0, 1, x.shape).astype(np.float32) * (
        np.float32(noise * gain / 10) + np.float32(noise) * np.sqrt(np.maximum(x, 0))
    )
    x = np.clip(x, 0, 1) ** np.float32(1 / 2.2)
    return cv2.cvtColor((x * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)


def _render_traverse(job: tuple) -> list[dict]:
    """Every sample of one traverse, images encoded (``.jpg`` RGB, ``.png`` APS): ``job`` =
    ``(seed, length_m, traverse index, name, [(place, split)], spacing_m)``."""
    from evpr.datasets.writer import encode_image

    seed, length_m, ti, name, layout, spacing = job
    maker = SampleMaker(seed, length_m)
    out = []
    for k, _ in layout:
        res = maker.sample(name, ti, k, (k + 1.5) * spacing)
        res["rgb"], res["aps"] = encode_image(res["rgb"], ".jpg"), encode_image(res["aps"], ".png")
        out.append(res)
    return out


def render_traverses(jobs: list[tuple], workers: int | None = None):
    """Yield :func:`_render_traverse` of each job, in order, from ``workers`` processes."""
    import os

    n = min(len(jobs), workers or len(os.sched_getaffinity(0)))
    if n <= 1:
        yield from map(_render_traverse, jobs)
        return
    import multiprocessing as mp

    cv2.setNumThreads(1)
    with mp.get_context("fork").Pool(n) as pool:
        yield from pool.imap(_render_traverse, jobs)
