"""The procedural street world: the layout of a straight, unrolled street along the route.

Coordinates (metres): ``s`` along the route (the camera drives towards +s), ``x`` lateral
(+ right), ``y`` up from the road. The street is a straight corridor in ``(s, x)``; the GPS
route (:mod:`.route`) bends, but its bends are not rendered (see ``docs/simulator.md``).

Cross-section, from the road centre outwards on each side::

    |x| < ROAD_HALF_M          asphalt: two lanes (Australia drives on the left) + kerb lane
    FURNITURE_D_M              plane of street furniture: lamps, trees, signs, parked cars
    ROAD_HALF_M .. facade      footpath (concrete, verge)
    9.5 .. 17 m                front row of buildings (setback varies by building)
    36 .. 55 m                 background row (tree lines, far buildings), seen through gaps

Everything a camera sees lies on planar, textured surfaces: the ground plane, building front
faces (``x = +-d``) and near side walls (``s = s0``), and the furniture planes
(``x = +-FURNITURE_D_M``, with alpha). Their textures live in one atlas indexed by ``s`` (see
:class:`World`); :mod:`.textures` draws them, :mod:`.render` ray-casts them; :mod:`.worldgen`
puts the plan and the paint together.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from evpr.datasets.simulate.scene import SceneStyle

RES_M = 0.1  # texel size of every texture band, metres
BACK_M = 12.0  # atlas starts this far before s = 0
FAR_M = 150.0  # rendering distance; the atlas extends this far past the route's end
ROAD_HALF_M = 6.0
FURNITURE_D_M = 6.8
FACADE_H_M = 16.0  # height of the facade texture band (buildings are capped at this)
BG_H_M = 14.0
FURNITURE_H_M = 8.0
GROUND_HALF_M = 15.0  # the ground band covers |x| <= this
FUR_PAD = 5  # transparent texel rows around each furniture band (a multiple of the coarse grid)
LANE_X_M = -1.8  # centre of the left lane: the camera's nominal lateral position

DISTRICTS = ("commercial", "residential", "industrial", "park", "highrise")

# emission ids in the atlas (0 = none); illumination.emission_lut maps them to light levels
ID_WINDOW = (1, 200)  # office / flat windows (random id: the lit subset varies with it)
ID_SHOP = (201, 230)
ID_SIGN = (231, 250)
ID_PANEL = 251  # back-lit advertising panels (bus stops)
ID_LAMP = 255


@dataclass(frozen=True)
class Band:
    """A horizontal band of the atlas: ``rows`` texel rows starting at ``row0``.

    For vertical surfaces row ``row0`` is the top (``y = height_m``); for the ground band row
    ``row0`` is ``x = -GROUND_HALF_M``.
    """

    row0: int
    rows: int
    height_m: float


@dataclass
class BuildingRow:
    """Buildings of one row on one side, sorted by ``s0`` (arrays of shape (N,), metres).

    ``d`` is the lateral distance of the front face from the road centre, ``depth`` the
    footprint depth behind it, ``h`` the height; ``band`` names the texture band.
    """

    s0: np.ndarray
    s1: np.ndarray
    d: np.ndarray
    h: np.ndarray
    depth: np.ndarray
    band: str
    style: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.s0)


@dataclass
class World:
    """The street world and its textures.

    Attributes:
        length_m: route length (the camera drives ``0 <= s <= length_m``).
        s_origin: ``s`` of the left edge of atlas column 0 (``-BACK_M``).
        atlas_rgb: uint8 (Ha, Wa, 3) linear albedo x 255 (RGB) of the opaque surfaces; bands
            ``fac_l``, ``fac_r``, ``bg_l``, ``bg_r``, ``ground``.
        atlas_y: uint8 (Ha, Wa) luminance albedo of ``atlas_rgb``.
        atlas_id: uint8 (Ha, Wa) emission ids (``ID_*``).
        fur_rgba: uint8 (Hf, Wa, 4) furniture albedo + alpha; bands ``fur_l``, ``fur_r``.
        fur_ya: uint8 (Hf, Wa, 2) furniture luminance albedo and alpha.
        fur_id: uint8 (Hf, Wa) emission ids of the furniture.
        bands: band name -> :class:`Band` (atlas and furniture bands share one namespace).
        rows: ``(side, row)`` -> :class:`BuildingRow`, side -1 (left) / +1 (right), row
            ``"front"`` / ``"bg"``.
        lamps: float (L, 3) street lamp heads: ``s``, ``x``, ``y`` (metres).
        intersections: float (I, 2) cross streets: centre ``s`` and width (metres).
        districts: list of ``(s0, s1, kind)``.
        scene: the route's street grammar and materials (:class:`SceneStyle`; today's by
            default).
        district_scenes: each district's own style where they differ (a ``city``); empty:
            every district has ``scene``.
    """

    length_m: float
    s_origin: float
    atlas_rgb: np.ndarray
    atlas_y: np.ndarray
    atlas_id: np.ndarray
    fur_rgba: np.ndarray
    fur_ya: np.ndarray
    fur_id: np.ndarray
    bands: dict[str, Band]
    rows: dict[tuple[int, str], BuildingRow]
    lamps: np.ndarray
    intersections: np.ndarray
    districts: list[tuple[float, float, str]]
    scene: SceneStyle = field(default_factory=SceneStyle)
    district_scenes: list[SceneStyle] = field(default_factory=list)

    def scene_of(self, district: int) -> SceneStyle:
        """The style of district number ``district`` (``scene`` unless they differ)."""
        return self.district_scenes[district] if self.district_scenes else self.scene

    @property
    def res(self) -> float:
        return RES_M

    def col(self, s: np.ndarray | float) -> np.ndarray | float:
        """Continuous atlas column (pixel-centre convention of ``cv2.remap``) of ``s``."""
        return (np.asarray(s) - self.s_origin) / RES_M - 0.5

    def front_profile(self, side: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Setback and height (metres) of the front building at ``s`` on ``side`` (0, 0 in gaps)."""
        row = self.rows[(side, "front")]
        s = np.asarray(s, dtype=np.float64)
        i = np.searchsorted(row.s0, s, side="right") - 1
        ok = (i >= 0) & (s < row.s1[np.clip(i, 0, None)])
        ic = np.clip(i, 0, len(row) - 1)
        return np.where(ok, row.d[ic], 0.0), np.where(ok, row.h[ic], 0.0)


def band_layout() -> tuple[dict[str, Band], int, int]:
    """Bands of the opaque atlas and of the furniture atlas, and their row counts."""
    bands: dict[str, Band] = {}
    r = 0
    for name, h in (
        ("fac_l", FACADE_H_M),
        ("fac_r", FACADE_H_M),
        ("bg_l", BG_H_M),
        ("bg_r", BG_H_M),
    ):
        n = round(h / RES_M)
        bands[name] = Band(r, n, h)
        r += n
    n = round(2 * GROUND_HALF_M / RES_M)
    bands["ground"] = Band(r, n, 2 * GROUND_HALF_M)
    rows_atlas = r + n
    # furniture bands are sampled with alpha outside their height too: keep transparent rows
    # (FUR_PAD) above, between and below them
    n = round(FURNITURE_H_M / RES_M)
    bands["fur_l"] = Band(FUR_PAD, n, FURNITURE_H_M)
    bands["fur_r"] = Band(2 * FUR_PAD + n, n, FURNITURE_H_M)
    return bands, rows_atlas, 3 * FUR_PAD + 2 * n


def side_band(side: int, kind: str) -> str:
    """Band name of a surface kind (``fac``, ``bg``, ``fur``) on ``side`` (-1 / +1)."""
    return f"{kind}_{'l' if side < 0 else 'r'}"


def plan_districts(
    rng: np.random.Generator, s_lo: float, s_hi: float, scene: SceneStyle = SceneStyle()
) -> list[tuple[float, float, str]]:
    """Consecutive districts of 120-420 m (parks 80-180 m; times the scene's length scale),
    no kind twice in a row, drawn with the scene's weights."""
    out, s, prev = [], s_lo, ""
    weights = dict(zip(DISTRICTS, scene.district_weights, strict=True))
    scale = scene.district_length_scale
    while s < s_hi:
        kinds = [k for k in DISTRICTS if k != prev]
        p = np.array([weights[k] for k in kinds])
        kind = str(rng.choice(kinds, p=p / p.sum()))
        length = float(rng.uniform(120, 420)) if kind != "park" else float(rng.uniform(80, 180))
        length *= scale
        out.append((s, min(s + length, s_hi), kind))
        s, prev = s + length, kind
    return out


def plan_intersections(
    rng: np.random.Generator, s_lo: float, s_hi: float, spacing_scale: float = 1.0
) -> np.ndarray:
    """Cross streets every 110-320 m (times ``spacing_scale``): (I, 2) centre ``s`` and width."""
    out, s = [], s_lo + rng.uniform(40, 150)
    while s < s_hi:
        out.append((s, rng.uniform(11, 16)))
        s += rng.uniform(110, 320) * spacing_scale
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def district_index(districts: list[tuple[float, float, str]], s: float) -> int:
    """The number of the district that holds ``s`` (the last one past the end)."""
    for i, (a, b, _) in enumerate(districts):
        if a <= s < b:
            return i
    return len(districts) - 1


# width range, gap range, gap probability, setback range, height range, depth range
STYLE = {
    "commercial": ((6, 15), (0.0, 2.5), 0.35, (9.5, 10.5), (5.0, 12.0), (12, 20)),
    "residential": ((9, 16), (2.0, 7.0), 0.85, (11.0, 16.0), (3.5, 7.5), (10, 14)),
    "industrial": ((18, 45), (2.0, 10.0), 0.6, (11.0, 17.0), (5.0, 9.0), (20, 40)),
    "park": ((0, 0), (0, 0), 1.0, (0, 0), (0, 0), (0, 0)),
    "highrise": ((14, 30), (1.0, 5.0), 0.5, (10.0, 13.0), (10.0, FACADE_H_M), (15, 25)),
}


def plan_front_row(
    rng: np.random.Generator,
    s_lo: float,
    s_hi: float,
    districts: list[tuple[float, float, str]],
    intersections: np.ndarray,
    styles: Sequence[SceneStyle] | None = None,
) -> BuildingRow:
    """The front row of one side: buildings separated by gaps, none across a cross street
    (setbacks, heights and gaps as the district's :data:`STYLE`, adjusted by ``styles``: one
    per district; None: today's in every one)."""
    blocked = [(c - w / 2 - 1.0, c + w / 2 + 1.0) for c, w in intersections]
    s0, s1, d, h, depth, style = [], [], [], [], [], []
    s = s_lo
    while s < s_hi:
        i = district_index(districts, s)
        kind, st = districts[i][2], SceneStyle() if styles is None else styles[i]
        wr, gr, gp, dr, hr, der = STYLE[kind]
        if kind == "park":
            s += rng.uniform(8, 20)
            continue
        w = rng.uniform(*wr)
        a, b = s, s + w
        for c0, c1 in blocked:
            if a < c1 and b > c0:  # overlaps a cross street: stop before it, resume after it
                b = c0
                if b - a < 3.0:
                    a, b = c1, c1 + w
        if b - a >= 3.0:
            s0.append(a)
            s1.append(b)
            d.append(rng.uniform(*dr) + st.setback_offset_m)
            h.append(min(rng.uniform(*hr) * st.height_scale, FACADE_H_M - 0.2))
            depth.append(rng.uniform(*der))
            style.append(kind)
        s = b + (rng.uniform(*gr) * st.gap_scale if rng.random() < gp else 0.0)
    arr = [np.array(v, dtype=np.float64) for v in (s0, s1, d, h, depth)]
    return BuildingRow(*arr, band="fac", style=style)


def plan_bg_row(
    rng: np.random.Generator, s_lo: float, s_hi: float, tree_share: float = 0.45
) -> BuildingRow:
    """The background row: contiguous far buildings and tree lines (``tree_share`` of them;
    no gaps)."""
    s0, s1, d, h, depth, style = [], [], [], [], [], []
    s = s_lo
    while s < s_hi:
        w = rng.uniform(12, 45)
        s0.append(s)
        s1.append(s + w)
        d.append(rng.uniform(36, 55))
        kind = "trees" if rng.random() < tree_share else "far"
        h.append(rng.uniform(6, BG_H_M - 0.2) if kind == "far" else rng.uniform(7, 12))
        depth.append(30.0)
        style.append(kind)
        s += w
    arr = [np.array(v, dtype=np.float64) for v in (s0, s1, d, h, depth)]
    return BuildingRow(*arr, band="bg", style=style)


def plan_lamps(
    rng: np.random.Generator, s_lo: float, s_hi: float, spacing_scale: float = 1.0
) -> np.ndarray:
    """Street lamps on both sides every 26-38 m (times ``spacing_scale``; staggered): (L, 3)
    ``s``, ``x`` of the head, height."""
    out = []
    for side, phase in ((-1, 0.0), (1, 15.0)):
        s = s_lo + phase + rng.uniform(0, 10)
        while s < s_hi:
            out.append((s, side * (FURNITURE_D_M - 1.6), 6.6))
            s += rng.uniform(26, 38) * spacing_scale
    lamps = np.array(out, dtype=np.float64).reshape(-1, 3)
    return lamps[np.argsort(lamps[:, 0])]
