"""Rendering the samples of a dataset: one sample = a DVS burst, an APS frame and an RGB frame.

The parent process builds the world (deterministic from the seed) and forks workers that
share it copy-on-write; each worker bakes the lighting of the traverse it is working on and
renders whole chunks of consecutive samples. A sample's random draws come from
``(seed, traverse, sample)`` only, so the output does not depend on the number of workers.

Events are simulated, and written, only around the samples: the DVS runs from
``margin_us`` before each sample's 25 ms window to its end, starting from the sensor's
stationary state (see :meth:`DvsSensor.burst`). Rendering 1 kHz sub-frames for the whole
drive would cost ~40x more; nothing in the pipeline reads events outside sample windows.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import cv2
import numpy as np

from evpr.core.geo import EARTH_RADIUS_M
from evpr.datasets.simulate import illumination as IL
from evpr.datasets.simulate.cameras import Camera
from evpr.datasets.simulate.dvs import DvsConfig, DvsSensor
from evpr.datasets.simulate.randomise import Look
from evpr.datasets.simulate.render import Intrinsics, Renderer
from evpr.datasets.simulate.route import TRAVERSES, Route, Trajectory
from evpr.datasets.simulate.world import World

log = logging.getLogger(__name__)

SENSOR = (346, 260)  # DAVIS346
WINDOW_US = 25_000  # the paper's event window (Sec. III-A, IV-A)


@dataclass(frozen=True)
class RenderConfig:
    """What every worker needs besides the world (small; pickled into the workers)."""

    seed: int
    traverses: tuple[str, ...]
    dvs_rate_hz: float = 1000.0
    margin_us: int = 0
    jitter_m: float = 1.5
    gps_sigma_m: float = 1.0
    vehicles: bool = True
    look: Look = Look()

    @property
    def dvs(self) -> DvsConfig:
        """The route's DVS parameters (its :class:`~evpr.datasets.simulate.randomise.Look`)."""
        return self.look.dvs


class SampleRenderer:
    """Renders samples; one per process (holds the renderers, sensors and a lighting cache)."""

    def __init__(self, world: World, route: Route, cfg: RenderConfig):
        self.world, self.route, self.cfg = world, route, cfg
        look = cfg.look
        self.dvs_r = Renderer(world, Intrinsics.from_hfov(*SENSOR, look.aps.hfov_deg))
        self.rgb_r = Renderer(
            world, Intrinsics.from_hfov(look.rgb.width, look.rgb.height, look.rgb.hfov_deg)
        )
        self.sensor = DvsSensor(*SENSOR, cfg.dvs, seed=cfg.seed)
        # a fleet: each traverse's own event camera (its own fixed pattern too)
        self.sensor_by_traverse = {
            t: DvsSensor(*SENSOR, c, seed=cfg.seed * 1000 + 1 + cfg.traverses.index(t))
            for t, c in look.dvs_by_traverse.items()
        }
        self.aps = Camera(look.aps, seed=cfg.seed)
        self.rgb = Camera(look.rgb, seed=cfg.seed)
        self.rgb_by_traverse = {t: self.rgb.with_white_balance(wb) for t, wb in look.rgb_wb.items()}
        self.traj = {n: Trajectory(TRAVERSES[n], route.length_m, cfg.seed) for n in cfg.traverses}
        rate = look.scene.vehicles_scale
        self.veh = {
            n: (t.vehicles(route.length_m, cfg.seed, rate) if cfg.vehicles else [])
            for n, t in self.traj.items()
        }
        self._lit: tuple[str, IL.Lighting] | None = None

    def lighting(self, traverse: str) -> IL.Lighting:
        """The baked lighting of ``traverse``: its scenario under the look's light for it
        (cached for the traverse last asked for)."""
        if self._lit is None or self._lit[0] != traverse:
            self._lit = None  # free the previous one first
            self._lit = (traverse, IL.bake(self.world, scenario_of(traverse, self.cfg.look),
                                           self.route.heading_at))  # fmt: skip
        return self._lit[1]

    def sample(self, traverse: str, index: int, s_place: float) -> dict:
        """Render one place visit; returns t_us, lat, lon, events, rgb and aps (BGR uint8)."""
        cfg = self.cfg
        for r in (self.dvs_r, self.rgb_r):  # deterministic whatever the worker schedule
            r.reset_cache()
        ti = cfg.traverses.index(traverse)
        rng = np.random.default_rng([cfg.seed, ti, index, 0x5A])
        traj, veh = self.traj[traverse], self.veh[traverse]
        lit = self.lighting(traverse)
        s = s_place + rng.uniform(-cfg.jitter_m, cfg.jitter_m)
        t_us = int(round(float(traj.t_at(s))))
        # DVS: sub-frame renders at dvs_rate_hz over [t - window - margin, t]
        t0 = t_us - WINDOW_US - cfg.margin_us
        n = int(math.ceil((t_us - t0) * cfg.dvs_rate_hz * 1e-6))
        times = [int(round(t0 + (t_us - t0) * k / n)) for k in range(n + 1)]
        last = []

        def frames():  # one render at a time, consumed by the DVS while in cache
            for t in times:
                last[:] = [self.dvs_r.render(traj.pose(t), lit, vehicles=veh)]
                yield t, last[0]

        sensor = self.sensor_by_traverse.get(traverse, self.sensor)
        events = sensor.burst(frames(), rng)
        meter = metered(last[0])
        aps = self._frame(self.aps, self.dvs_r, traj, lit, veh, t_us, meter, rng)
        rgb_cam = self.rgb_by_traverse.get(traverse, self.rgb)
        rgb = self._frame(rgb_cam, self.rgb_r, traj, lit, veh, t_us, meter, rng)
        p = self.route.latlon(float(traj.s_at(t_us)))[0]
        noise = rng.normal(0, cfg.gps_sigma_m, 2)
        lat = p[0] + math.degrees(noise[0] / EARTH_RADIUS_M)
        lon = p[1] + math.degrees(noise[1] / (EARTH_RADIUS_M * math.cos(math.radians(p[0]))))
        return {"t_us": t_us, "lat": lat, "lon": lon, "events": events, "rgb": rgb, "aps": aps}

    def _frame(
        self, cam: Camera, renderer: Renderer, traj, lit, veh, t_us, meter, rng
    ) -> np.ndarray:
        """One camera frame whose exposure ends at ``t_us`` (rendered at its middle, blurred
        along the motion during the exposure)."""
        exp_us, gain = cam.auto_exposure(meter)
        dx = cam.spec.mount_dx
        mid = traj.pose(t_us - exp_us / 2, dx)
        L, depth = renderer.render(mid, lit, color=True, vehicles=veh, depth=True)
        L = cam.motion_blur(L, depth, traj.pose(t_us - exp_us, dx), traj.pose(t_us, dx))
        return cam.expose(L, exp_us, gain, rng)


def scenario_of(traverse: str, look: Look) -> IL.Scenario:
    """The lighting scenario ``traverse`` is rendered in: its Brisbane-Event-VPR scenario
    under the light ``look`` draws for it (today's scenario without one)."""
    return look.light_for(traverse).apply(IL.SCENARIOS[TRAVERSES[traverse].scenario])


def metered(L: np.ndarray) -> float:
    """Average-metering radiance of a scene, as auto-exposure sees it: the geometric mean
    (lamps and the sun in view do not make the rest of the scene dark)."""
    return float(np.exp(np.log(np.asarray(L, np.float32) + np.float32(1e-3)).mean()))


# --- multiprocessing ---------------------------------------------------------------------------
_SHARED: dict = {}


def _init_worker() -> None:
    cv2.setNumThreads(1)
    _SHARED["renderer"] = SampleRenderer(_SHARED["world"], _SHARED["route"], _SHARED["cfg"])


def _render_chunk(chunk: list[tuple[str, int, float]]) -> list[dict]:
    r, exts = _SHARED["renderer"], _SHARED.get("encode")
    out = [r.sample(t, i, s) for t, i, s in chunk]
    if exts:  # encode in the worker: the parent only writes bytes (and the pipe carries less)
        from evpr.datasets.writer import encode_image

        for res in out:
            res["rgb"], res["aps"] = (
                encode_image(res["rgb"], exts[0]),
                encode_image(res["aps"], exts[1]),
            )
    return out


def render_all(
    world: World,
    route: Route,
    cfg: RenderConfig,
    tasks: list[tuple[str, int, float]],
    workers: int | None = None,
    chunk: int = 6,
    encode: tuple[str, str] | None = None,
):
    """Yield the rendered samples of ``tasks`` in order (a generator; forks ``workers``).

    With ``encode = (rgb_ext, aps_ext)`` the images come as the bytes of those files
    (:func:`evpr.datasets.format.encode_image`), encoded in the workers."""
    workers = workers if workers is not None else min(len(os.sched_getaffinity(0)), 8)
    chunks = [tasks[i : i + chunk] for i in range(0, len(tasks), chunk)]
    _SHARED.update(world=world, route=route, cfg=cfg, encode=encode)
    if workers <= 1:
        try:
            _init_worker()
            for c in chunks:
                yield from _render_chunk(c)
        finally:
            _SHARED.clear()
        return
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # no OpenCV worker threads alive across fork
    try:
        with ctx.Pool(workers, initializer=_init_worker) as pool:
            for res in pool.imap(_render_chunk, chunks):
                yield from res
    finally:
        cv2.setNumThreads(threads)
        _SHARED.clear()
