"""The route (GPS), the traverses (how each drive differs) and the places sampled along it.

The GPS track is a smooth random walk of the heading, a few km long, starting at a fictional
point in western Brisbane; it never comes back within :data:`MIN_SELF_DISTANCE_M` of itself,
so that distance along the route and distance on the map agree for retrieval. The rendered
street is this route straightened (:mod:`.world`); the heading still turns the sun.

Each traverse revisits the same places as a real drive does (Brisbane-Event-VPR drives one
route six times): its own speed profile (slower at night), lateral position in the lane, a
slow wander of yaw and pitch plus engine / road vibration, GPS noise, and optionally moving
vehicles. Places are every ``spacing_m`` metres in contiguous train / val / test stretches
separated by gaps without samples wider than the 35 m evaluation radius; every traverse
samples each place within +-``jitter_m`` of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evpr.core.geo import EARTH_RADIUS_M
from evpr.datasets.simulate.geometry import Pose
from evpr.datasets.simulate.vehicles import Vehicle

ORIGIN_LATLON = (-27.5010, 152.9540)  # fictional start, Brisbane's western suburbs
MIN_SELF_DISTANCE_M = 120.0
CAMERA_H_M = 1.45
LANE_X_M = -1.8  # left lane (Brisbane drives on the left)


@dataclass(frozen=True)
class TraverseSpec:
    """How one drive differs from the others (speeds m/s, offsets m, angles degrees)."""

    name: str
    scenario: str
    speed: float
    lateral: float
    yaw_bias: float
    pitch_bias: float
    vehicles_per_km: float = 6.0


TRAVERSES: dict[str, TraverseSpec] = {
    t.name: t
    for t in (
        TraverseSpec("daytime", "daytime", 11.5, 0.0, 0.0, 0.0),
        TraverseSpec("sunset1", "sunset1", 11.0, 0.25, 0.6, 0.3),
        TraverseSpec("sunset2", "sunset2", 12.0, -0.2, -0.5, -0.2),
        TraverseSpec("sunrise", "sunrise", 12.5, 0.35, 0.4, -0.4),
        TraverseSpec("morning", "morning", 10.5, -0.3, -0.8, 0.4),
        TraverseSpec("night", "night", 9.5, 0.15, 0.3, 0.2),
    )
}


class Route:
    """GPS of the route: positions every metre of ``s`` (the distance along it)."""

    def __init__(self, length_m: float, seed: int):
        self.length_m = float(length_m)
        for attempt in range(50):
            rng = np.random.default_rng([seed, 0x20E7E, attempt])
            s = np.arange(0.0, self.length_m + 2.0, 1.0)
            # heading: a random walk smoothed over ~150 m, within +-70 deg of a mean direction
            steps = rng.normal(0, 1, len(s))
            k = np.exp(-0.5 * (np.arange(-450, 451) / 150.0) ** 2)
            walk = np.convolve(steps, k / k.sum())[450 : 450 + len(s)]
            walk = walk / (np.abs(walk).max() + 1e-9) * math.radians(70)
            heading = rng.uniform(0, 2 * math.pi) + walk
            east = np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]))])
            north = np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]))])
            if _self_distance(east, north) >= MIN_SELF_DISTANCE_M:
                break
        self.s, self.heading, self.east, self.north = s, heading, east, north
        lat0 = math.radians(ORIGIN_LATLON[0])
        self.lat = ORIGIN_LATLON[0] + np.degrees(north / EARTH_RADIUS_M)
        self.lon = ORIGIN_LATLON[1] + np.degrees(east / (EARTH_RADIUS_M * math.cos(lat0)))

    def heading_at(self, s) -> np.ndarray:
        """Compass heading (radians, 0 = north, clockwise) at ``s`` (clamped to the route)."""
        return np.interp(s, self.s, self.heading)

    def latlon(self, s) -> np.ndarray:
        """(N, 2) latitude, longitude (degrees) at ``s`` (N,)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        return np.stack([np.interp(s, self.s, self.lat), np.interp(s, self.s, self.lon)], -1)


def _self_distance(east: np.ndarray, north: np.ndarray, step: int = 10) -> float:
    """Smallest map distance between points more than 3 x MIN_SELF_DISTANCE_M apart along the route."""
    p = np.stack([east[::step], north[::step]], -1)
    d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    i, j = np.indices(d.shape)
    far = np.abs(i - j) * step > 3 * MIN_SELF_DISTANCE_M
    return float(d[far].min()) if far.any() else float("inf")


class Trajectory:
    """One traverse's drive: time <-> position, and the camera pose at any time.

    Args:
        spec: the traverse.
        length_m: route length.
        seed: dataset seed; t0_us: time of ``s = 0`` (microseconds).
    """

    def __init__(self, spec: TraverseSpec, length_m: float, seed: int, t0_us: int = 1_000_000):
        self.spec = spec
        rng = np.random.default_rng([seed, 0x7EA, sum(map(ord, spec.name))])
        s = np.arange(-20.0, length_m + 40.0, 0.5)
        v = spec.speed * (
            1
            + 0.12 * np.sin(2 * math.pi * s / rng.uniform(300, 600) + rng.uniform(0, 6.3))
            + 0.08 * np.sin(2 * math.pi * s / rng.uniform(80, 160) + rng.uniform(0, 6.3))
        )
        v = np.maximum(v, 4.0)
        dt = np.diff(s) / (0.5 * (v[1:] + v[:-1]))
        t = np.concatenate([[0.0], np.cumsum(dt)])
        t -= np.interp(0.0, s, t)
        self.s_grid, self.t_grid = s, t * 1e6 + t0_us  # us
        self.phase = rng.uniform(0, 2 * math.pi, 8)
        self.wander = (rng.uniform(120, 260), rng.uniform(40, 90), rng.uniform(150, 300))

    def t_at(self, s) -> np.ndarray:
        """Time (us, float) at which the car is at ``s``."""
        return np.interp(s, self.s_grid, self.t_grid)

    def s_at(self, t_us) -> np.ndarray:
        return np.interp(t_us, self.t_grid, self.s_grid)

    def pose(self, t_us: float, mount_dx: float = 0.0) -> Pose:
        """Camera pose at ``t_us``: slow lateral / yaw / pitch wander and ~8-15 Hz vibration."""
        sp, ph = self.spec, self.phase
        s = float(self.s_at(t_us))
        ts = t_us * 1e-6
        x = (
            LANE_X_M
            + sp.lateral
            + 0.25 * math.sin(2 * math.pi * s / self.wander[0] + ph[0])
            + mount_dx
        )
        yaw = math.radians(
            sp.yaw_bias
            + 0.8 * math.sin(2 * math.pi * s / self.wander[1] + ph[1])
            + 0.08 * math.sin(2 * math.pi * 9.0 * ts + ph[2])
        )
        pitch = math.radians(
            sp.pitch_bias
            + 0.4 * math.sin(2 * math.pi * s / self.wander[2] + ph[3])
            + 0.08 * math.sin(2 * math.pi * 13.0 * ts + ph[4])
            + 0.03 * math.sin(2 * math.pi * 31.0 * ts + ph[5])
        )
        h = CAMERA_H_M + 0.01 * math.sin(2 * math.pi * 11.0 * ts + ph[6])
        return Pose(s=s, x=x, h=h, yaw=yaw, pitch=pitch, t_us=int(t_us))

    def vehicles(self, length_m: float, seed: int, rate_scale: float = 1.0) -> list[Vehicle]:
        """Oncoming cars in the right lane and a few cars pulling away ahead of us
        (``rate_scale`` times the traverse's vehicles per km)."""
        sp = self.spec
        rng = np.random.default_rng([seed, 0xCA2, sum(map(ord, sp.name))])
        n = int(rng.poisson(sp.vehicles_per_km * rate_scale * length_m / 1000.0))
        out = []
        t_end = float(self.t_grid[-1]) * 1e-6
        for _ in range(n):
            w, h = rng.uniform(1.7, 2.0), rng.uniform(1.4, 2.2)
            rgb = tuple(float(c) for c in rng.uniform(0.05, 0.7, 3))
            t_meet = rng.uniform(0, t_end)
            s_meet = float(self.s_at(t_meet * 1e6))
            if rng.random() < 0.7:  # oncoming: meets us at t_meet
                v = -rng.uniform(9, 15)
                x = 1.8 + rng.uniform(-0.3, 0.3)
            else:  # ahead: 15-40 m in front of us at t_meet, slightly faster
                v = sp.speed + rng.uniform(0.5, 2.0)
                s_meet += rng.uniform(15, 40)
                x = LANE_X_M + rng.uniform(-0.2, 0.2)
            out.append(Vehicle(s0=s_meet - v * t_meet, v=v, x=x, width=w, height=h, rgb=rgb))
        return out


@dataclass(frozen=True)
class Layout:
    """The places: positions along the route (m) and their splits, plus the route length."""

    s: np.ndarray
    split: np.ndarray
    length_m: float
    segments: dict[str, tuple[float, float]]


def plan_places(
    n_places: int, spacing_m: float, test_min_m: float, val_frac: float, gap_m: float
) -> Layout:
    """``n_places`` places ``spacing_m`` apart in three contiguous stretches: train, val, test.

    The test stretch is the larger of ``test_min_m`` and 8 % of the places (the paper's Table I
    fraction), val is ``val_frac`` of them, train the rest; ``gap_m`` without places separates
    two stretches (wider than the 35 m evaluation radius, so no place has a neighbour of
    another split).
    """
    n_test = max(int(math.ceil(test_min_m / spacing_m)), int(round(0.08 * n_places)))
    n_val = max(1, int(round(val_frac * n_places)))
    n_train = n_places - n_test - n_val
    if n_train < 1:
        raise ValueError(f"{n_places} places are too few for a {n_test}-place test stretch")
    s, split, seg = [], [], {}
    pos = 30.0
    for name, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        a = pos
        for _ in range(n):
            s.append(pos)
            split.append(name)
            pos += spacing_m
        seg[name] = (a, pos - spacing_m)
        pos += gap_m
    length = pos - gap_m + 30.0
    return Layout(np.array(s), np.array(split), length, seg)
