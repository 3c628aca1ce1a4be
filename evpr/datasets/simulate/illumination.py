"""Baked lighting of a scenario on the world: irradiance and radiance atlases.

The scene is Lambertian: ``radiance = albedo * irradiance + emission``. Irradiance is smooth,
so it is baked per scenario on a coarse grid (0.5 m, :data:`COARSE`) laid out like the
texture atlas: direct sun with cast shadows (the opposite row of buildings across the street;
long at sunset and sunrise), sky ambient with a little occlusion near the ground, and the
cones of the street lamps at night. Emission (lit windows, shop fronts, signs, lamp heads,
panels) is a per-texel level from :func:`~.scenarios.emission_lut`, log-encoded. For the grey
renders of the DVS, the full-resolution luminance radiance is baked too. Headlights, glare and
haze depend on the camera and are added by the renderer. Scenarios: :mod:`.scenarios`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.scenarios import (  # noqa: F401  (re-exported)
    EMISSION_STOPS,
    HEADLIGHT_INTENSITY,
    LAMP_INTENSITY,
    SCENARIOS,
    Scenario,
    emission,
    emission_lut,
    sky_gradient,
    sun_glow,
)

COARSE = 5  # coarse irradiance texel = COARSE x RES_M
FUR_CODE_MIN, FUR_CODE_STOPS = -8.0, 11.0  # 8-bit log code of furniture radiance: 2^-8 .. 2^15
FUR_LUT = np.exp2(np.arange(256) / FUR_CODE_STOPS + FUR_CODE_MIN).astype(np.float32)


@dataclass
class Lighting:
    """The baked lighting of one scenario on one world.

    Attributes:
        scenario: the :class:`Scenario`.
        em_lut: float32 (256,) radiance of each (interpolated) emission level.
        atlas_e: uint8 (Ha, Wa) emission level of the opaque atlas.
        fur_e: uint8 (Hf, Wa) emission level of the furniture.
        irr: float32 (Ha/5, Wa/5, 3) irradiance of the opaque atlas (coarse), RGB.
        fur_irr: float32 (Hf/5, Wa/5, 3) the same for the furniture bands.
        rad_y: float32 (Ha, Wa) luminance radiance of the opaque atlas (albedo x irradiance
            + emission, full resolution): what the grey (DVS) renders sample.
        rad_ya: float32 (Ha, Wa, 2) ``rad_y`` and the luminance albedo (0..1), when the
            scenario has headlights (else None).
        fur_rad: uint8 (Hf, Wa, 2 or 3) furniture radiance code (:data:`FUR_LUT` decodes
            it), alpha and, when the scenario has headlights, albedo (x 255).
        sun_rel_az: float64 (Wa/5,) sun azimuth relative to the driving direction, radians
            (+ = to the right), per coarse column.
    """

    scenario: Scenario
    em_lut: np.ndarray
    atlas_e: np.ndarray
    fur_e: np.ndarray
    irr: np.ndarray
    fur_irr: np.ndarray
    rad_y: np.ndarray
    rad_ya: np.ndarray | None
    fur_rad: np.ndarray
    sun_rel_az: np.ndarray

    @property
    def any_emission(self) -> bool:
        """Whether anything emits light in this scenario (else emission terms are skipped)."""
        return bool(self.em_lut.any())


def _radiance(
    y8: np.ndarray, irr_y: np.ndarray, e8: np.ndarray, em_lut: np.ndarray, chunk: int = 4096
) -> np.ndarray:
    """Full-resolution luminance radiance ``y/255 * upsample(irr_y) + em_lut[e]``, float32."""
    out = np.empty(y8.shape, np.float32)
    n = y8.shape[1]
    for c0 in range(0, n, chunk * COARSE):
        c1 = min(n, c0 + chunk * COARSE)
        k0 = c0 // COARSE
        k1 = min(irr_y.shape[1], -(-c1 // COARSE) + 1)
        up = cv2.resize(
            irr_y[:, k0:k1],
            ((k1 - k0) * COARSE, irr_y.shape[0] * COARSE),
            interpolation=cv2.INTER_LINEAR,
        )
        up = up[: y8.shape[0], : c1 - c0]
        o = out[:, c0:c1]
        np.multiply(y8[:, c0:c1], up * np.float32(1 / 255), out=o)
        o += cv2.LUT(e8[:, c0:c1], em_lut)  # em_lut[e8], ~8x faster than NumPy indexing
    return out


def _coarse_s(world: W.World, n: int) -> np.ndarray:
    return world.s_origin + (np.arange(n) * COARSE + COARSE / 2) * W.RES_M


def _coarse_v(band: W.Band) -> np.ndarray:
    """Heights (or ground x) of the coarse texel centres of a band (band-relative rows)."""
    n = -(-band.rows // COARSE)
    return (np.arange(n) * COARSE + COARSE / 2) * W.RES_M


def _sun_factor(world, side, d_self, y, s, el, az) -> np.ndarray:
    """Direct-sun factor (cos incidence x unshadowed) of vertical surfaces facing the road.

    ``y`` (R,) heights, ``s`` (C,) positions, ``az`` (C,) relative sun azimuth; surfaces at
    lateral distance ``d_self`` on ``side``. Shadow caster: the opposite front row.
    """
    cos_inc = -side * np.cos(el) * np.sin(az)  # normal (0, -side, 0)
    sin_a = np.maximum(np.abs(np.sin(az)), 1e-3)
    d_opp, _ = world.front_profile(-side, s)
    lateral = d_self + np.where(d_opp > 0, d_opp, 60.0)
    travel = lateral / sin_a
    s_arrive = s + travel * np.cos(az)
    d2, h2 = world.front_profile(-side, s_arrive)
    rise = (d_self + np.where(d2 > 0, d2, 60.0)) / sin_a * np.tan(max(el, 1e-3))
    soft = np.clip((y[:, None] + rise[None, :] - h2[None, :]) / 0.6 + 0.5, 0, 1)
    return np.where(cos_inc > 0, cos_inc, 0)[None, :] * soft


def _ground_sun(world, x, s, el, az) -> np.ndarray:
    """Direct-sun factor of the ground at lateral ``x`` (R,) and ``s`` (C,)."""
    side = np.where(np.sin(az) >= 0, 1, -1)  # the sun is on this side
    sin_a = np.maximum(np.abs(np.sin(az)), 1e-3)
    out = np.empty((len(x), len(s)))
    for sd in (-1, 1):
        cols = side == sd
        if not cols.any():
            continue
        sc, azc, sa = s[cols], az[cols], sin_a[cols]
        d0, _ = world.front_profile(sd, sc)
        lateral = np.where(d0 > 0, d0, 60.0)[None, :] - sd * x[:, None]
        s_arrive = sc[None, :] + lateral / sa[None, :] * np.cos(azc)[None, :]
        d2, h2 = world.front_profile(sd, s_arrive)
        lateral = np.where(d2 > 0, d2, 60.0) - sd * x[:, None]
        rise = lateral / sa[None, :] * np.tan(max(el, 1e-3))
        out[:, cols] = np.clip((rise - h2) / 0.6 + 0.5, 0, 1) * (lateral > 0)
    return out * max(np.sin(el), 0.0)


def _lamp_light(world, sc, band_kind, side, coord, s, out) -> None:
    """Add street-lamp irradiance (in place) to ``out`` (R, C) of a band.

    ``coord`` (R,): heights of a vertical band at lateral ``side * d`` or ground x.
    """
    if sc.lamps <= 0:
        return
    for s_l, x_l, y_l in world.lamps:
        c0 = np.searchsorted(s, s_l - 45.0)
        c1 = np.searchsorted(s, s_l + 45.0)
        if c1 <= c0:
            continue
        ds = s[c0:c1][None, :] - s_l
        if band_kind == "ground":
            dx = coord[:, None] - x_l
            dy = -y_l
            cos_n = y_l  # surface normal up
        else:
            d_self = band_kind
            dx = side * d_self - x_l
            dy = coord[:, None] - y_l
            cos_n = np.maximum(-side * -dx, 0.0) if np.ndim(dx) == 0 else 0.0  # normal (0,-side,0)
        r2 = ds**2 + dx**2 + dy**2
        r = np.sqrt(r2)
        down = np.clip(-dy / r, 0, 1)  # the fixture points down
        out[:, c0:c1] += sc.lamps * LAMP_INTENSITY * (cos_n / r) * down / r2 * (down > 0.05)


def bake(world: W.World, sc: Scenario, heading_rad) -> Lighting:
    """Bake the lighting of ``sc`` on ``world``; ``heading_rad(s)`` gives the route's compass
    heading (radians) at positions ``s`` (used for the sun's azimuth relative to the street)."""
    lut = emission_lut(sc)
    atlas_e = cv2.LUT(world.atlas_id, lut)
    fur_e = cv2.LUT(world.fur_id, lut)
    n_c = -(-world.atlas_rgb.shape[1] // COARSE)
    s = _coarse_s(world, n_c)
    az = np.radians(sc.sun_azimuth_deg) - np.asarray(heading_rad(s))
    el = np.radians(sc.sun_elevation_deg)
    sun_rgb, sky_rgb = np.array(sc.sun_rgb), np.array(sc.sky_rgb)
    lamp_rgb = np.array(sc.lamp_rgb)

    def vertical(band: W.Band, side: int, d_self: float | None):
        y = band.height_m - _coarse_v(band)
        if d_self is None:  # background row: lit by the sun without shadows
            sun = np.maximum(-side * np.cos(el) * np.sin(az), 0)[None, :] * np.ones((len(y), 1))
            d_self = 45.0
        else:
            sun = _sun_factor(world, side, d_self, y, s, el, az)
        amb = (0.55 + 0.45 * np.clip(y / 10.0, 0, 1))[:, None] * 0.5 * np.ones((1, len(s)))
        lamp = np.zeros_like(amb)
        _lamp_light(world, sc, d_self, side, y, s, lamp)
        return (
            sc.sun * sun[..., None] * sun_rgb
            + sc.sky * amb[..., None] * sky_rgb
            + lamp[..., None] * lamp_rgb
        )

    def facade_d(side):  # representative setback per coarse column for shadows / lamps
        d, _ = world.front_profile(side, s)
        return float(np.median(d[d > 0])) if np.any(d > 0) else 10.0

    blocks = []
    for name in ("fac_l", "fac_r", "bg_l", "bg_r"):
        side = -1 if name.endswith("l") else 1
        blocks.append(
            vertical(world.bands[name], side, facade_d(side) if name.startswith("fac") else None)
        )
    gb = world.bands["ground"]
    x = -W.GROUND_HALF_M + _coarse_v(gb)
    gsun = _ground_sun(world, x, s, el, np.asarray(az))
    lamp = np.zeros((len(x), len(s)))
    _lamp_light(world, sc, "ground", 0, x, s, lamp)
    amb = 0.8 * np.ones_like(lamp)
    blocks.append(
        sc.sun * gsun[..., None] * sun_rgb
        + sc.sky * amb[..., None] * sky_rgb
        + lamp[..., None] * lamp_rgb
    )
    irr = np.concatenate(blocks, axis=0).astype(np.float32)
    fur = [vertical(world.bands[n], sd, W.FURNITURE_D_M) for n, sd in (("fur_l", -1), ("fur_r", 1))]
    pad = np.zeros((W.FUR_PAD // COARSE, *fur[0].shape[1:]))
    fur_irr = np.concatenate([pad, fur[0], pad, fur[1], pad], axis=0).astype(np.float32)
    lum = np.array([0.299, 0.587, 0.114], np.float32)
    em_lut = emission(np.arange(256, dtype=np.uint8), sc.emission)
    # furniture for grey renders: radiance log-coded in 8 bits (FUR_CODE_STOPS levels per factor
    # 2 from 2^FUR_CODE_MIN), alpha and (with headlights) the albedo, all uint8
    fur_l = _radiance(world.fur_ya[..., 0], np.ascontiguousarray(fur_irr @ lum), fur_e, em_lut)
    code = np.clip(
        np.round((np.log2(np.maximum(fur_l, 1e-12)) - FUR_CODE_MIN) * FUR_CODE_STOPS), 0, 255
    )
    chans = [code.astype(np.uint8), world.fur_ya[..., 1]]
    if sc.headlights > 0:  # the albedo, lit by the headlights at render time
        chans.append(world.fur_ya[..., 0])
    fur_rad = cv2.merge(chans)
    rad_y = _radiance(world.atlas_y, np.ascontiguousarray(irr @ lum), atlas_e, em_lut)
    rad_ya = None
    if sc.headlights > 0:  # radiance + albedo, for the headlights added at render time
        rad_ya = np.empty((*rad_y.shape, 2), np.float32)
        rad_ya[..., 0] = rad_y
        rad_ya[..., 1] = world.atlas_y * np.float32(1 / 255)
    return Lighting(
        scenario=sc,
        em_lut=em_lut,
        atlas_e=atlas_e,
        fur_e=fur_e,
        irr=irr,
        fur_irr=fur_irr,
        rad_y=rad_y,
        rad_ya=rad_ya,
        fur_rad=fur_rad,
        sun_rel_az=az,
    )
