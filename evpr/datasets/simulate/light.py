"""The light of a traverse as knobs: what ``--randomise scene`` and ``city`` draw per traverse.

A :class:`LightStyle` adjusts one traverse's :class:`~evpr.datasets.simulate.scenarios.Scenario`
(the hour, the weather and the city's lights of that drive). Its defaults change nothing: a
plain route is lit as before the knobs existed. Domain randomisation of the light follows
Tobin et al. (IROS 2017) and Tremblay et al. (CVPRW 2018).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from evpr.datasets.simulate.ranges import Range
from evpr.datasets.simulate.scenarios import Scenario


@dataclass(frozen=True)
class LightStyle:
    """Adjustments to one traverse's lighting; the defaults change nothing.

    Attributes:
        sun_azimuth_offset_deg: added to the sun's azimuth (another hour or season).
        sun_elevation_offset_deg: added to the sun's elevation where the sun is up; it stays
            at least 0.5 deg above the horizon, and a night stays a night.
        sun_gain: scales the direct sun (clouds: below 1).
        sky_gain: scales the sky: its ambient light and the dome's radiance.
        haze_scale: scales the extinction length of the air (fog: below 1).
        lamp_gain: scales the street lamps' intensity where they are on.
        lit_scale: scales the shares of lit windows, shops and signs (at most all).
    """

    sun_azimuth_offset_deg: float = 0.0
    sun_elevation_offset_deg: float = 0.0
    sun_gain: float = 1.0
    sky_gain: float = 1.0
    haze_scale: float = 1.0
    lamp_gain: float = 1.0
    lit_scale: float = 1.0

    def apply(self, sc: Scenario) -> Scenario:
        """``sc`` under this light (``sc`` itself at the defaults)."""
        if self == LightStyle():
            return sc
        elevation = sc.sun_elevation_deg
        if sc.sun > 0:
            elevation = max(0.5, elevation + self.sun_elevation_offset_deg)
        lit = self.lit_scale
        return replace(
            sc,
            sun_elevation_deg=elevation,
            sun_azimuth_deg=(sc.sun_azimuth_deg + self.sun_azimuth_offset_deg) % 360.0,
            sun=sc.sun * self.sun_gain,
            sky=sc.sky * self.sky_gain,
            zenith=sc.zenith * self.sky_gain,
            horizon=sc.horizon * self.sky_gain,
            haze_m=sc.haze_m * self.haze_scale,
            lamps=sc.lamps * self.lamp_gain,
            windows_lit=min(1.0, sc.windows_lit * lit),
            shops_lit=min(1.0, sc.shops_lit * lit),
            signs_lit=min(1.0, sc.signs_lit * lit),
        )


#: The knobs of the light (per traverse), by field name.
LIGHT_KNOBS = tuple(f.name for f in fields(LightStyle))

#: Their ranges in the ``scene`` and ``city`` presets (today's values inside every range).
LIGHT_RANGES = dict(
    sun_azimuth_offset_deg=Range(-60.0, 60.0),
    sun_elevation_offset_deg=Range(-3.0, 10.0),
    sun_gain=Range(0.3, 1.3, log=True),
    sky_gain=Range(0.6, 1.8, log=True),
    haze_scale=Range(0.3, 3.0, log=True),
    lamp_gain=Range(0.5, 2.0, log=True),
    lit_scale=Range(0.4, 2.5, log=True),
)


def draw_light(
    knobs: dict[str, Range], seed: int, traverses: tuple[str, ...]
) -> tuple[dict[str, LightStyle], dict[str, dict[str, float]]]:
    """Each traverse's :class:`LightStyle` under the light knobs of ``knobs`` (none drawn:
    no entry), and what was drawn."""
    names = [k for k in LIGHT_KNOBS if k in knobs]
    if not names:
        return {}, {}
    light, drawn = {}, {}
    for t in traverses:
        rng = np.random.default_rng([seed, 0xD0, 0x11, *t.encode()])
        drawn[t] = {k: round(knobs[k].draw(rng), 6) for k in names}
        light[t] = LightStyle(**drawn[t])
    return light, drawn
