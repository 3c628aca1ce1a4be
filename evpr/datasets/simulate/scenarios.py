"""The illumination scenarios of the six Brisbane-Event-VPR traverses, and emission levels.

Radiance is in arbitrary linear units, roughly cd/m^2: a white wall facing the afternoon sun
is ~10^4, a lamp-lit road at night ~10, a street lit only by the night sky ~1. Traverse times are
those of Brisbane-Event-VPR (local time, late April 2020: sunset ~17:35, sunrise ~06:10, the
sun in the north-west in the afternoon and north-east in the morning): daytime 15:10, sunset1
17:03, sunset2 17:24, sunrise 06:20, morning 09:14, night 18:12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evpr.datasets.simulate import world as W

EMISSION_STOPS = 16.0  # emission level steps per factor 2 of radiance
_LUM = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class Scenario:
    """Lighting of one traverse.

    Sun angles are in degrees (azimuth: compass, 0 = north, 90 = east); ``sun`` is the
    radiance of a white surface facing the sun, ``sky`` that of a white surface under the
    open sky; ``zenith`` / ``horizon`` are sky radiances; ``haze_m`` the extinction length of
    the air (inf = clear); ``lamps`` the intensity of a street lamp (0 = off); ``windows_lit``
    etc. the fractions of lit windows, shops and signs; ``emission`` the radiance of emission
    level 255; ``headlights`` the intensity of the car's low beams; ``glare`` the strength of
    veiling glare from a low sun.
    """

    name: str
    sun_elevation_deg: float
    sun_azimuth_deg: float
    sun: float
    sun_rgb: tuple[float, float, float]
    sky: float
    sky_rgb: tuple[float, float, float]
    zenith: float
    horizon: float
    zenith_rgb: tuple[float, float, float]
    horizon_rgb: tuple[float, float, float]
    haze_m: float = float("inf")
    lamps: float = 0.0
    lamp_rgb: tuple[float, float, float] = (1.0, 0.82, 0.6)
    windows_lit: float = 0.0
    shops_lit: float = 0.0
    signs_lit: float = 0.0
    emission: float = 0.0
    headlights: float = 0.0
    glare: float = 0.0


# fmt: off
SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "daytime", sun_elevation_deg=32, sun_azimuth_deg=305, sun=9000, sun_rgb=(1.0, 0.97, 0.92),
            sky=2500, sky_rgb=(0.75, 0.85, 1.0), zenith=3500, horizon=6000,
            zenith_rgb=(0.35, 0.55, 1.0), horizon_rgb=(0.75, 0.85, 1.0), haze_m=900,
        ),
        Scenario(  # low warm sun, long shadows, glare when driving west
            "sunset1", sun_elevation_deg=6, sun_azimuth_deg=290, sun=2800, sun_rgb=(1.0, 0.72, 0.45),
            sky=450, sky_rgb=(0.7, 0.7, 0.85), zenith=500, horizon=1800,
            zenith_rgb=(0.35, 0.45, 0.8), horizon_rgb=(1.0, 0.7, 0.45), haze_m=600, glare=0.5,
        ),
        Scenario(  # the sun on the horizon: dusk, lamps coming on
            "sunset2", sun_elevation_deg=1.0, sun_azimuth_deg=288, sun=700, sun_rgb=(1.0, 0.55, 0.3),
            sky=120, sky_rgb=(0.6, 0.6, 0.85), zenith=100, horizon=500,
            zenith_rgb=(0.25, 0.3, 0.6), horizon_rgb=(1.0, 0.55, 0.35), haze_m=500, lamps=0.6,
            windows_lit=0.12, shops_lit=0.5, signs_lit=0.4, emission=20000, glare=0.7,
        ),
        Scenario(  # just risen in the east, morning mist, lamps still on
            "sunrise", sun_elevation_deg=4, sun_azimuth_deg=72, sun=1800, sun_rgb=(1.0, 0.78, 0.55),
            sky=300, sky_rgb=(0.7, 0.75, 0.9), zenith=300, horizon=1200,
            zenith_rgb=(0.4, 0.5, 0.85), horizon_rgb=(1.0, 0.78, 0.55), haze_m=350, lamps=0.4,
            windows_lit=0.05, shops_lit=0.2, signs_lit=0.2, emission=20000, glare=0.6,
        ),
        Scenario(  # overcast and hazy: diffuse light, no shadows, low contrast far away
            "morning", sun_elevation_deg=40, sun_azimuth_deg=50, sun=600, sun_rgb=(1.0, 1.0, 1.0),
            sky=3800, sky_rgb=(0.9, 0.92, 0.95), zenith=5000, horizon=5500,
            zenith_rgb=(0.85, 0.87, 0.9), horizon_rgb=(0.9, 0.9, 0.92), haze_m=140,
        ),
        Scenario(  # after dusk: street lamps, lit windows and shops, headlights; dark elsewhere
            # (18:12 is ~37 min after sunset: the last of the twilight plus the city's sky glow
            # still light the facades dimly; the cameras run out of exposure and gain)
            "night", sun_elevation_deg=-8, sun_azimuth_deg=270, sun=0.0, sun_rgb=(1, 1, 1),
            sky=6.0, sky_rgb=(0.6, 0.65, 1.0), zenith=1.0, horizon=4.0,
            zenith_rgb=(0.2, 0.25, 0.45), horizon_rgb=(0.5, 0.4, 0.35), haze_m=1500, lamps=1.0,
            windows_lit=0.08, shops_lit=0.2, signs_lit=0.25, emission=20000, headlights=1.0,
        ),
    )
}
# fmt: on

LAMP_INTENSITY = 900.0  # radiance of white paper 1 m below a lamp at full intensity
HEADLIGHT_INTENSITY = 600.0  # radiance of a white surface 1 m ahead, in the beam


# emission radiance (same units as the scene) of the lit sources at night
EMISSION = {"window": (5.0, 25.0), "shop": 25.0, "sign": 60.0, "panel": 50.0, "lamp": 20000.0}


def _level(radiance) -> np.ndarray:
    """Emission level of a radiance (level 255 = the lamp heads)."""
    return 255 - np.round(EMISSION_STOPS * np.log2(EMISSION["lamp"] / np.asarray(radiance)))


def emission_lut(sc: Scenario) -> np.ndarray:
    """uint8 (256,) emission level per atlas id under ``sc`` (0 = dark)."""
    lut = np.zeros(256, np.uint8)
    ids = np.arange(256)
    lo, hi = W.ID_WINDOW
    win = (ids >= lo) & (ids < hi) & ((ids - lo) / (hi - lo) < sc.windows_lit)
    w0, w1 = EMISSION["window"]
    lut[win] = _level(w0 + (ids[win] * 37 % 50) / 50 * (w1 - w0))  # each window its own light
    lo, hi = W.ID_SHOP
    lut[(ids >= lo) & (ids < hi) & ((ids - lo) / (hi - lo) < sc.shops_lit)] = _level(
        EMISSION["shop"]
    )
    lo, hi = W.ID_SIGN
    lut[(ids >= lo) & (ids < hi) & ((ids - lo) / (hi - lo) < sc.signs_lit)] = _level(
        EMISSION["sign"]
    )
    if sc.lamps > 0:
        lut[W.ID_PANEL] = _level(EMISSION["panel"])
        lut[W.ID_LAMP] = 255
    return lut


def emission(level: np.ndarray, scale: float) -> np.ndarray:
    """Radiance of (bilinearly sampled) emission levels: ``scale * 2^((level - 255) / 16)``,
    0 at level 0. float32, same shape."""
    if scale <= 0:
        return np.zeros(level.shape, np.float32)
    e = np.exp2((level.astype(np.float32) - 255.0) / EMISSION_STOPS) - np.float32(
        2.0 ** (-255 / EMISSION_STOPS)
    )
    return np.maximum(e, 0, out=e) * np.float32(scale)


def sky_gradient(sc: Scenario, sin_elev: np.ndarray, color: bool) -> list[np.ndarray]:
    """Sky dome radiance (without the sun's glow) at elevation ``asin(sin_elev)``: one float32
    array per plane (3 if ``color`` else 1 luminance), shaped like ``sin_elev``."""
    k = np.sqrt(np.clip(sin_elev, 0, 1)).astype(np.float32)
    zen = sc.zenith_rgb if color else (float(np.dot(sc.zenith_rgb, (0.299, 0.587, 0.114))),)
    hor = sc.horizon_rgb if color else (float(np.dot(sc.horizon_rgb, (0.299, 0.587, 0.114))),)
    return [
        np.float32(sc.horizon * h) + k * np.float32(sc.zenith * z - sc.horizon * h)
        for z, h in zip(zen, hor, strict=True)
    ]


def sun_glow(sc: Scenario, cos_sun: np.ndarray) -> np.ndarray:
    """Aureole around the sun (luminance, float32) for rays at ``acos(cos_sun)`` from it."""
    c = cos_sun - np.float32(1)
    return np.float32(sc.sun) * (
        np.float32(0.6) * np.exp(c * np.float32(30)) + np.float32(0.05) * np.exp(c * np.float32(3))
    )
