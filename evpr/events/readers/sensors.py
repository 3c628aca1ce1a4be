"""Sensor geometry of Prophesee RAW files whose header does not give it.

Older Metavision versions wrote RAW headers without a ``% geometry`` / ``% format ...;width=``
line, only the camera's HAL plugin and system ID (``% plugin_name hal_plugin_gen41_evk3``,
``% system_ID 48``). Metavision opens them because those name the sensor; so does evpr, with the
table below. Failing that, :func:`geometry_from_bounds` infers the geometry from the events.

Sources: the system IDs and sensor generations of Prophesee's OpenEB
(``hal_psee_plugins/include/devices/utils/device_system_id.h``) and the sensors' resolutions in
Prophesee's and Sony's public data sheets: Gen3 / Gen3.1 VGA 640x480, Gen4 / Gen4.1 and
IMX636 / IMX646 HD 1280x720, IMX637 / IMX647 640x512, GenX320 320x320 (the i.MX8 kits carry it),
Gen1 ATIS QVGA 304x240.
"""

from __future__ import annotations

import re

import numpy as np

#: Sensor name -> (width, height), pixels.
SENSORS: dict[str, tuple[int, int]] = {
    "gen1": (304, 240),
    "gen3": (640, 480),
    "gen31": (640, 480),
    "gen4": (1280, 720),
    "gen41": (1280, 720),
    "imx636": (1280, 720),
    "imx646": (1280, 720),
    "imx637": (640, 512),
    "imx647": (640, 512),
    "genx320": (320, 320),
}

#: Metavision system IDs (``% system_ID``) -> sensor (OpenEB's ``SystemId``).
SYSTEM_IDS: dict[int, str] = {
    0x08: "gen1", 0x09: "gen1", 0x0A: "gen1", 0x0B: "gen1", 0x0D: "gen1", 0x0F: "gen1",
    0x15: "gen3", 0x17: "gen3", 0x97: "gen3", 0x19: "gen3", 0x99: "gen3", 0x1D: "gen3",
    0x21: "gen3", 0xA1: "gen3",
    0x1C: "gen31", 0x22: "gen31", 0xA2: "gen31", 0x23: "gen31", 0x28: "gen31", 0x29: "gen31",
    0x1A: "gen4", 0x9A: "gen4", 0x1E: "gen4", 0x1F: "gen4", 0x20: "gen4", 0x2E: "gen4",
    0x27: "gen41", 0x30: "gen41",
    0x31: "imx636", 0x32: "imx636", 0x3A: "imx636",
    0x34: "imx637", 0x35: "imx646", 0x36: "imx647",
    0x40: "genx320",
}  # fmt: skip

#: Plugin-name fragments -> sensor, most specific first (``hal_plugin_gen41_evk3``,
#: ``hal_plugin_imx636_evk4``, ``hal_plugin_genx320_mp``, ``hal_plugin_imx8_...``).
_PLUGIN_PATTERNS: tuple[tuple[str, str], ...] = (
    (r"genx320|imx8", "genx320"),
    (r"imx636|imx646|imx637|imx647", ""),  # the name itself
    (r"gen41", "gen41"),
    (r"gen4", "gen4"),
    (r"gen31", "gen31"),
    (r"gen3", "gen3"),
    (r"gen1|atis", "gen1"),
)

#: Prophesee geometries a RAW file's event bounds are rounded up to (the smallest holding them).
STANDARD = sorted(set(SENSORS.values()), key=lambda wh: wh[0] * wh[1])

#: Common sensors of any make, for files of no vendor (text, npy): DVS128 128x128, DAVIS240
#: 240x180, ATIS 304x240, DVXplorer Lite 320x240, GenX320 320x320, DAVIS346 346x260, VGA
#: 640x480, IMX637 640x512, HD 1280x720.
STANDARD_ANY = sorted(
    {(128, 128), (240, 180), (320, 240), (346, 260), *SENSORS.values()},
    key=lambda wh: wh[0] * wh[1],
)


def _int(text: str) -> int | None:
    text = text.strip().lower()
    try:
        return int(text, 16) if text.startswith("0x") else int(text)
    except ValueError:
        return None


def sensor_from_header(header: dict) -> tuple[int, int, str] | None:
    """``(width, height, why)`` from a parsed RAW header's plugin name, system ID or sensor
    name (``why`` quotes the line used), or None when none of them names a known sensor."""
    plugin = str(header.get("plugin_name", "")).lower()
    for pattern, name in _PLUGIN_PATTERNS:
        m = re.search(pattern, plugin)
        if m:
            name = name or m.group(0)
            return (*SENSORS[name], f"% plugin_name {header['plugin_name']}")
    sid = _int(str(header.get("system_id", "")))
    if sid is not None and sid in SYSTEM_IDS:
        return (*SENSORS[SYSTEM_IDS[sid]], f"% system_ID {header['system_id']}")
    name = str(header.get("sensor_name", "")).lower().replace(".", "").replace("_", "")
    if name in SENSORS:
        return (*SENSORS[name], f"% sensor_name {header['sensor_name']}")
    return None


def geometry_from_bounds(
    events: np.ndarray, candidates: list[tuple[int, int]] | None = None
) -> tuple[int, int]:
    """The smallest of ``candidates`` (default :data:`STANDARD`) holding every event, else the
    bounds themselves (``max x + 1``, ``max y + 1``); (1, 1) for no events."""
    if len(events) == 0:
        return 1, 1
    w, h = int(events["x"].max()) + 1, int(events["y"].max()) + 1
    for sw, sh in candidates or STANDARD:
        if w <= sw and h <= sh:
            return sw, sh
    return w, h
