"""Perspective rendering of the street world: linear radiance images for a batch of poses.

:mod:`.geometry` finds each pixel's surface; here textures are read with ``cv2.remap`` over
the atlas window in view and lit. Grey renders (the DVS's sub-frames) sample the baked
luminance radiance atlas; colour renders (the cameras) combine albedo, coarse irradiance and
emission. Both add the car's headlights, aerial haze, the sky dome and the veiling glare of
a low sun, composite the furniture planes with alpha, then draw moving vehicles.

Rendering a batch (the ~26 sub-frames of a DVS burst, or the renders of one motion-blurred
exposure) in one vectorised pass is what makes 1 kHz sub-frames affordable.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from evpr.datasets.simulate import illumination as IL
from evpr.datasets.simulate import world as W
from evpr.datasets.simulate.geometry import Caster, Geometry, Intrinsics, Pose
from evpr.datasets.simulate.vehicles import Vehicle, draw_vehicles

__all__ = ["Intrinsics", "Pose", "REMAP_LIMIT", "Renderer", "Vehicle", "remap"]

_LUM = np.array([0.299, 0.587, 0.114], np.float32)
_F = np.float32

#: ``cv2.remap`` refuses sources and destinations with a side of ``SHRT_MAX`` (32767) pixels or
#: more (it stores the integer part of the coordinates as 16-bit). The full-resolution atlases
#: are looked up through the window in view, but the coarse irradiance is passed whole: one
#: column per 0.5 m, past the limit from a 16.2 km route on (~1610 places at 10 m).
REMAP_LIMIT = 32767
_REMAP_MARGIN = 8  # texels around the looked-up coordinates: covers the taps of any interpolation


def _span(v: np.ndarray, n: int) -> tuple[int, int]:
    """``[lo, hi)`` of source indices, within ``[0, n)``, that could be read at the
    coordinates ``v``; ``lo`` is even, so that shifting by it keeps the ties of OpenCV's
    round-half-to-even (``INTER_NEAREST``) where they were."""
    lo = max(math.floor(float(v.min())) - _REMAP_MARGIN, 0)
    return lo - lo % 2, min(math.floor(float(v.max())) + _REMAP_MARGIN + 1, n)


def _remap_into(out, src, mx, my, interpolation, limit) -> None:
    """``out[...] = cv2.remap(src, mx, my)`` for a ``src`` of any size: remaps from the crop
    of ``src`` that covers the coordinates (shifted by the crop's offset), splitting the
    destination in halves while the crop, or the destination, is still too large.

    Exact for finite coordinates: the shift is by an integer (exact in float32 below 2^24,
    and even), every texel inside the source that a lookup can tap is inside the crop, and
    lookups that tap texels outside the crop tap texels outside the source. (What OpenCV
    returns at a NaN or infinite coordinate depends on its neighbours in the SIMD lanes: not
    reproducible either way. The renderer's maps are finite.)"""
    h, w = src.shape[:2]
    ok = (
        np.isfinite(mx)
        & np.isfinite(my)
        & (mx > -_REMAP_MARGIN)
        & (mx < w + _REMAP_MARGIN)
        & (my > -_REMAP_MARGIN)
        & (my < h + _REMAP_MARGIN)
    )
    if not ok.any():  # every lookup outside the source: the border value (BORDER_CONSTANT, 0)
        out[...] = 0
        return
    c0, c1 = _span(mx[ok], w)
    r0, r1 = _span(my[ok], h)
    if max(mx.shape) < limit and c1 - c0 < limit and r1 - r0 < limit:
        out[...] = cv2.remap(src[r0:r1, c0:c1], mx - _F(c0), my - _F(r0), interpolation)
        return
    ax = 0 if mx.shape[0] >= mx.shape[1] else 1
    k = mx.shape[ax] // 2
    for part in (slice(None, k), slice(k, None)):
        ix = (part, slice(None)) if ax == 0 else (slice(None), part)
        _remap_into(out[ix], src, mx[ix], my[ix], interpolation, limit)


def remap(
    src: np.ndarray,
    mx: np.ndarray,
    my: np.ndarray,
    interpolation: int = cv2.INTER_LINEAR,
    limit: int | None = None,
) -> np.ndarray:
    """``cv2.remap(src, mx, my, interpolation)`` (float32 maps, constant zero border) without
    its size limit: sources and maps with every side below ``limit`` (default
    :data:`REMAP_LIMIT`) go to OpenCV as they are; larger ones are remapped from crops
    (:func:`_remap_into`), with the same result wherever OpenCV would accept the whole source.
    A lower ``limit`` (or :data:`REMAP_LIMIT`) is for the tests only: it forces the crops."""
    limit = REMAP_LIMIT if limit is None else limit
    h, w = src.shape[:2]
    if max(h, w, *mx.shape) < limit:
        return cv2.remap(src, mx, my, interpolation)
    out = np.empty((*mx.shape, *src.shape[2:]), src.dtype)
    _remap_into(out, src, mx, my, interpolation, limit)
    return out


def _over(q: np.ndarray, p: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Composite ``q`` over ``p`` with ``alpha``: ``p + alpha * (q - p)``, in place on ``q``
    (returned). The one compositing step of the furniture, windowed or not, so that both
    paths compute the same floats in the same order."""
    q -= p
    q *= alpha
    q += p
    return q


class Renderer:
    """Renders ``world`` through a camera of intrinsics ``intr``."""

    def __init__(self, world: W.World, intr: Intrinsics, far_m: float = W.FAR_M):
        self.world, self.intr = world, intr
        self.caster = Caster(world, intr, far_m)
        self.beam_a = np.exp(-((self.caster.a0 / 0.5) ** 2)).astype(_F)[None, :]
        self._glow_cache: dict = {}  # reset per sample (reset_cache): no cross-sample reuse
        # per split column: the furniture band's first row for each column (left | right)
        cols = np.arange(intr.width)
        l0, r0 = world.bands["fur_l"].row0, world.bands["fur_r"].row0
        self._fur_row0 = [
            np.where(cols < k, l0, r0).astype(_F)[None, :] for k in range(intr.width + 1)
        ]

    def reset_cache(self) -> None:
        """Forget cached sun glow. Called at the start of every sample, so that a sample's
        output depends on (seed, traverse, index) only, not on which samples the same worker
        rendered before it."""
        self._glow_cache.clear()

    def render(
        self,
        poses: list[Pose] | Pose,
        lit: IL.Lighting,
        color: bool = False,
        vehicles=(),
        depth: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Linear radiance of each pose: float32 (N, H, W) luminance, or (N, H, W, 3) RGB if
        ``color`` (one :class:`Pose` instead of a list: (H, W) or (H, W, 3)). With ``depth``,
        also the depth of the opaque surface of each pixel, float32 (N, H, W) metres (inf on
        the sky)."""
        single = isinstance(poses, Pose)
        poses = [poses] if single else list(poses)
        g = self.caster.cast(poses)
        world, sc = self.world, lit.scenario
        sl = slice(g.c_lo, g.c_hi)
        r0 = self._beam_row(sc, g.b)  # rows >= r0 may be lit by the low beams
        e_head = None if r0 is None else self._headlights(sc, g.b.reshape(-1, 1)[r0:], g.t[r0:])
        if color:
            alb = cv2.split(remap(world.atlas_rgb[:, sl], g.mapx, g.mapy))
            em = (  # cv2.LUT: ~8x faster than indexing a table with an image
                cv2.LUT(remap(lit.atlas_e[:, sl], g.mapx, g.mapy), lit.em_lut)
                if lit.any_emission
                else None
            )
            irr = self._irr_half(lit.irr, g.mapx, g.mapy, g.c_lo, 0)
            L = []
            for c in range(3):
                if e_head is not None:
                    irr[c][r0:] += e_head
                L.append(cv2.multiply(alb[c], irr[c], scale=1 / 255, dtype=cv2.CV_32F))
                if em is not None:
                    L[c] += em * _F(sc.lamp_rgb[c])
        elif e_head is None:
            L = [remap(lit.rad_y[:, sl], g.mapx, g.mapy)]
        else:  # radiance and albedo (lit by the headlights) in one lookup
            ry = remap(lit.rad_ya[:, sl], g.mapx, g.mapy)
            L = [ry[..., 0].copy()]
            L[0][r0:] += ry[r0:, :, 1] * e_head
        if math.isfinite(sc.haze_m):
            L = self._hazed(L, sc, np.exp(g.t * _F(-1 / sc.haze_m)), color)  # 0 on the sky
        self._sky(L, sc, g, poses, lit, color)
        L = self._furniture(L, g, lit, color)
        if vehicles:
            draw_vehicles(
                L, poses, lit, g, vehicles, color, world, self.intr.height, self._headlights
            )
        H, Wd = self.intr.height, self.intr.width
        N = len(poses)
        out = cv2.merge(L).reshape(N, H, Wd, 3) if color else L[0].reshape(N, H, Wd)
        if depth:
            d = g.t.reshape(N, H, Wd)
            return (out[0], d[0]) if single else (out, d)
        return out[0] if single else out

    @staticmethod
    def _haze_colour(sc, color) -> list[float]:
        if color:
            return [sc.horizon * c for c in sc.horizon_rgb]
        return [sc.horizon * float(np.dot(sc.horizon_rgb, _LUM))]

    def _hazed(self, L, sc, tr, color):
        """``L * tr + haze * (1 - tr)`` per plane, in place (the planes are the render's own
        arrays); ``tr`` broadcasts against the planes."""
        for p, hz in zip(L, self._haze_colour(sc, color), strict=True):
            p -= _F(hz)  # (p - hz) * tr + hz, operation for operation
            p *= tr
            p += _F(hz)
        return L

    def _sky(self, L, sc, g: Geometry, poses, lit, color) -> None:
        """The sky dome where no surface is hit, and the veiling glare of a low sun.

        The dome's gradient is exact per row; the sun's aureole and the glare are smooth and
        are evaluated on a grid of 1/8 of the resolution and interpolated."""
        sun = sc.sun > 0 and sc.sun_elevation_deg > -3
        glare = sun and sc.glare > 0
        N, H, Wd = len(poses), self.intr.height, self.intr.width
        sky_rows = np.flatnonzero(g.sky.any(axis=1))
        if sky_rows.size == 0 and not glare:
            return
        glow = gl = None
        if sun:  # smooth: cached for poses within ~0.5 m and ~0.1 deg (the sub-frames of a burst)
            key = (
                sc.name,
                id(lit),
                tuple((round(p.s), round(p.yaw * 500), round(p.pitch * 500)) for p in poses),
            )
            hit = self._glow_cache.get(key)
            if hit is None:
                cos_sun = self._cos_sun_coarse(sc, g, poses, lit)  # (N, Hc, Wc)
                up = lambda a: np.concatenate([cv2.resize(x, (Wd, H)) for x in a])  # noqa: E731
                hit = (
                    up(IL.sun_glow(sc, cos_sun)),
                    up(_F(sc.glare * sc.sun * 0.03) * np.exp((cos_sun - _F(1)) * _F(6)))
                    if glare
                    else None,
                )
                if len(self._glow_cache) > 8:
                    self._glow_cache.clear()
                self._glow_cache[key] = hit
            glow, gl = hit
        if sky_rows.size:
            n_sky = int(sky_rows.max()) + 1
            sky = g.sky[:n_sky]
            b = g.b.reshape(N * H, 1)[:n_sky]
            grad = IL.sky_gradient(sc, -b / np.sqrt(_F(1) + b * b), color)
            for k, p in enumerate(L):
                v = (
                    grad[k]
                    if glow is None
                    else grad[k] + glow[:n_sky] * _F(sc.sun_rgb[k] if color else 1.0)
                )
                np.copyto(p[:n_sky], np.broadcast_to(v, sky.shape), where=sky)
        if gl is not None:
            for k, p in enumerate(L):
                p += gl * _F(sc.sun_rgb[k] if color else 1.0)

    def _cos_sun_coarse(self, sc, g: Geometry, poses, lit, step: int = 8) -> np.ndarray:
        """Cosine of the angle between the sun and the rays of a coarse pixel grid, (N, Hc, Wc)
        float32; grid points sit where ``cv2.resize`` to (W, H) samples them."""
        H, Wd, f = self.intr.height, self.intr.width, self.intr.f
        hc, wc = -(-H // step), -(-Wd // step)
        pr = (np.arange(hc) + 0.5) * H / hc - 0.5
        pc = (np.arange(wc) + 0.5) * Wd / wc - 0.5
        a = (pc - self.intr.cx) / f  # (Wc,)
        tp = np.tan(np.array([p.pitch for p in poses]))
        yaw = np.array([p.yaw for p in poses])
        b = (pr[None, :] - self.intr.cy) / f - tp[:, None]  # (N, Hc)
        fwd = np.cos(yaw)[:, None] - a[None, :] * np.sin(yaw)[:, None]
        lat = np.sin(yaw)[:, None] + a[None, :] * np.cos(yaw)[:, None]
        j = ((np.array([p.s for p in poses]) - self.world.s_origin) / (W.RES_M * IL.COARSE)).astype(
            int
        )
        az = lit.sun_rel_az[np.clip(j, 0, len(lit.sun_rel_az) - 1)]
        el = math.radians(sc.sun_elevation_deg)
        horiz = (fwd * np.cos(az)[:, None] + lat * np.sin(az)[:, None]) * math.cos(el)  # (N, Wc)
        rn = np.sqrt(1 + a[None, None, :] ** 2 + b[:, :, None] ** 2)
        return ((horiz[:, None, :] - b[:, :, None] * math.sin(el)) / rn).astype(_F)

    def _irr_half(
        self, src: np.ndarray, mx: np.ndarray, my: np.ndarray, col_off: int, row_off: int
    ) -> list[np.ndarray]:
        """Coarse irradiance looked up at half resolution and upsampled (it is smooth), as
        planes; ``mx``/``my`` are full-resolution atlas maps offset by ``col_off``/``row_off``."""
        cx = (mx[::2, ::2] + _F(col_off - 2)) * _F(1 / IL.COARSE)
        cy = (my[::2, ::2] + _F(row_off - 2)) * _F(1 / IL.COARSE)
        small = remap(src, cx, cy)  # src: the whole route (past REMAP_LIMIT when long)
        return cv2.split(
            cv2.resize(small, (mx.shape[1], mx.shape[0]), interpolation=cv2.INTER_LINEAR)
        )

    @staticmethod
    def _beam_row(sc, b: np.ndarray) -> int | None:
        """First of the N*H rows that the low beams can reach (they light only below the
        horizon; 0 for a batch of poses); None when the scenario has no headlights."""
        if sc.headlights <= 0:
            return None
        if b.shape[0] > 1:
            return 0
        return max(int(np.searchsorted(b[0, :, 0], _F(-0.03), side="right")) - 1, 0)

    def _headlights(self, sc, b_rows, t, cols: slice = slice(None)):
        """Irradiance of the car's low beams at depth ``t`` (rows, W) or (rows, 1) on the
        rows of ``b_rows`` (rows, 1) and the image columns ``cols``... or None."""
        if sc.headlights <= 0:
            return None
        beam = np.clip((b_rows + _F(0.03)) / _F(0.08), 0, 1) * self.beam_a[:, cols]
        tt = np.maximum(t, _F(2.5))  # inf (sky) gives 0
        return _F(sc.headlights * IL.HEADLIGHT_INTENSITY) * beam / (tt * tt)

    def _fur_remap(
        self, src: np.ndarray, g: Geometry, coarse: bool = False, win=None
    ) -> np.ndarray:
        """Remap a furniture atlas (rows as the world's furniture bands) for both sides at once,
        over the whole image or the rectangle ``win = (rows, cols)`` of it.

        Band-relative rows are clipped into the transparent padding around the bands, then
        offset by each column's band, so that every lookup is inside the source (OpenCV's
        out-of-range path is several times slower)."""
        P = W.FUR_PAD
        rs, cs = win if win is not None else (slice(None), slice(None))
        rows = self.world.bands["fur_l"].rows
        mx = g.fmx[rs, cs]
        my = np.clip(g.fmy[rs, cs], -P + 0.5, rows + P - 1.5)
        my += self._fur_row0[g.split][:, cs]
        if coarse:
            return cv2.merge(self._irr_half(src, mx, my, g.c_lo, 0))
        return remap(src[:, g.c_lo : g.c_hi], mx, my)

    def _fur_windows(self, g: Geometry, strip: int = 48) -> list[tuple[slice, slice]]:
        """Rectangles ``(rows, cols)`` of a single pose's image outside which its furniture is
        transparent: the columns in strips of ``strip``, each strip with the union of its
        columns' opaque rows (:attr:`Geometry.frows`). A grey render composites the furniture
        only inside them, ~45 % of the image; outside, alpha is exactly 0 and the pixel stays."""
        lo, hi = g.frows[0]
        out = []
        for c0 in range(0, lo.shape[0], strip):
            lw, hw = lo[c0 : c0 + strip], hi[c0 : c0 + strip]
            m = hw > lw
            cols = np.flatnonzero(m)
            if cols.size:
                out.append(
                    (
                        slice(int(lw[m].min()), int(hw[m].max())),
                        slice(c0 + int(cols[0]), c0 + int(cols[-1]) + 1),
                    )
                )
        return out

    def _furniture(self, L, g: Geometry, lit, color):
        sc = lit.scenario
        H = self.intr.height
        ft = np.where(np.isfinite(g.ft), g.ft, 1e6).astype(_F)  # (N, W), per column
        if not color and ft.shape[0] == 1:  # one pose: only where furniture can be opaque
            return self._furniture_grey(L, g, lit, ft)
        if ft.shape[0] > 1:
            ft = np.repeat(ft, H, axis=0)  # (N*H, W)
        r0 = self._beam_row(sc, g.b)
        e_head = (
            None
            if r0 is None
            else self._headlights(sc, g.b.reshape(-1, 1)[r0:], ft[r0:] if len(ft) > 1 else ft)
        )
        if color:
            f = cv2.split(self._fur_remap(self.world.fur_rgba, g))
            irr = cv2.split(self._fur_remap(lit.fur_irr, g, coarse=True))
            em = cv2.LUT(self._fur_remap(lit.fur_e, g), lit.em_lut) if lit.any_emission else None
            Lf = []
            for c in range(3):
                if e_head is not None:
                    irr[c][r0:] += e_head
                Lf.append(cv2.multiply(f[c], irr[c], scale=1 / 255, dtype=cv2.CV_32F))
                if em is not None:
                    Lf[c] += em * _F(sc.lamp_rgb[c])
            alpha = f[3] * _F(1 / 255)
        else:
            f = cv2.split(self._fur_remap(lit.fur_rad, g))  # uint8: radiance code, alpha[, albedo]
            Lf, alpha = [cv2.LUT(f[0], IL.FUR_LUT)], f[1] * _F(1 / 255)
            if e_head is not None:
                Lf[0][r0:] += f[2][r0:] * (e_head * _F(1 / 255))
        if math.isfinite(sc.haze_m):
            Lf = self._hazed(Lf, sc, np.exp(-ft / _F(sc.haze_m)), color)
        for p, q in zip(L, Lf, strict=True):
            _over(q, p, alpha)
        return Lf

    def _furniture_grey(self, L, g: Geometry, lit, ft):
        """:meth:`_furniture` of a grey render of one pose, in place on ``L``, computed only in
        :meth:`_fur_windows` (the same operations as over the whole image, pixel for pixel)."""
        sc = lit.scenario
        r0 = self._beam_row(sc, g.b)
        b_rows = g.b.reshape(-1, 1)
        tr = np.exp(-ft / _F(sc.haze_m)) if math.isfinite(sc.haze_m) else None
        for rs, cs in self._fur_windows(g):
            f = cv2.split(self._fur_remap(lit.fur_rad, g, win=(rs, cs)))
            q, alpha = cv2.LUT(f[0], IL.FUR_LUT), f[1] * _F(1 / 255)
            if r0 is not None and max(r0, rs.start) < rs.stop:
                ra = max(r0, rs.start)
                e_head = self._headlights(sc, b_rows[ra : rs.stop], ft[:, cs], cs)
                q[ra - rs.start :] += f[2][ra - rs.start :] * (e_head * _F(1 / 255))
            if tr is not None:
                self._hazed([q], sc, tr[:, cs], False)
            p = L[0][rs, cs]
            p[...] = _over(q, p, alpha)
        return L
