"""Ray casting of the street world for a batch of camera poses (vectorised over poses).

A pinhole camera at ``(s, x, h)`` with yaw (about the vertical, + right) and pitch (+ up;
small, applied as a shift of the principal row). Pixel ``(r, c)`` casts the ray
``(fwd_c, lat_c, -b_r)`` in ``(s, x, y)`` with ``a_c = (c - cx) / f``,
``b_r = (r - cy) / f - tan(pitch)``, ``fwd = cos(yaw) - a sin(yaw)``,
``lat = sin(yaw) + a cos(yaw)``; the ray parameter ``t`` is the depth along the optical axis.

Walls are vertical and roll is zero, so the horizontal part of a ray depends on its column
only: each column is cast analytically against every building in view (front faces
``x = +-d``, near side walls ``s = s0``), keeping the :data:`K_LAYERS` nearest hits. All
buildings are taller than the camera, so down a column the image is: sky, then the hits in
order of depth (each from its roof row down to the roof of the nearer ones), then the nearest
wall down to its base, then the ground. A pixel's surface follows from comparing ``b_r`` with
per-column thresholds and one table lookup. Furniture planes (``x = +-FURNITURE_D_M``) get
their own lookup; they are composited with alpha by :mod:`.render`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evpr.datasets.simulate import world as W

K_LAYERS = 3
_F = np.float32


@dataclass(frozen=True)
class Pose:
    """Camera pose: position (metres), yaw / pitch (radians), time (microseconds)."""

    s: float
    x: float
    h: float
    yaw: float = 0.0
    pitch: float = 0.0
    t_us: int = 0


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    f: float  # focal length, pixels
    cx: float
    cy: float

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return cls(width, height, f, (width - 1) / 2, (height - 1) / 2)


@dataclass
class Geometry:
    """Per-pixel surface lookup of N poses; maps are float32 (N*H, W) ready for ``cv2.remap``.

    ``mapx``/``mapy`` index the opaque atlas window ``[:, c_lo:c_hi]``; ``fmx``/``fmy`` the
    furniture band of each column's side (rows relative to the band's top); columns
    ``< split`` look at the left side.
    """

    mapx: np.ndarray
    mapy: np.ndarray
    t: np.ndarray  # depth (N*H, W), inf on the sky
    sky: np.ndarray  # bool (N*H, W)
    fmx: np.ndarray
    fmy: np.ndarray
    ft: np.ndarray  # (N, W) furniture depth per column (inf: none)
    frows: np.ndarray  # (N, 2, W) int: rows [lo, hi) where a column's furniture can be opaque
    c_lo: int
    c_hi: int
    b: np.ndarray  # (N, H, 1) float32
    fwd: np.ndarray  # (N, W) float64
    lat: np.ndarray
    split: int


class Caster:
    """Casts the rays of camera ``intr`` into ``world``."""

    def __init__(self, world: W.World, intr: Intrinsics, far_m: float = W.FAR_M):
        self.world, self.intr, self.far = world, intr, far_m
        self.a0 = (np.arange(intr.width) - intr.cx) / intr.f
        self.b0 = (np.arange(intr.height) - intr.cy) / intr.f
        self.cols = np.arange(intr.width, dtype=np.int32)
        parts = []  # every building of both sides and rows, sorted by s0
        for (side, _row), br in world.rows.items():
            band = world.bands[W.side_band(side, br.band)]
            vtop = band.row0 + band.height_m / W.RES_M
            n = len(br)
            parts.append(
                np.stack(
                    [np.full(n, side), br.s0, br.s1, br.d, br.depth, br.h, np.full(n, vtop)], 1
                )
            )
        b = np.concatenate(parts)
        b = b[np.argsort(b[:, 1])]
        self._bld = b.T.copy()  # (7, n): side, s0, s1, d, depth, h, vtop
        self._max_len = float((b[:, 2] - b[:, 1]).max()) if len(b) else 0.0

    def wall_hits(self, s, x, fwd, lat):
        """The K nearest wall hits per column of N poses: t, u (atlas s), vtop (atlas row of
        y = 0), wall height; float64 (N, K, W) each, t = inf where none."""
        N, Wd, K = fwd.shape[0], fwd.shape[1], K_LAYERS
        T = np.full((N, K, Wd), np.inf)
        U, VT, HH = np.zeros((N, K, Wd)), np.zeros((N, K, Wd)), np.zeros((N, K, Wd))
        i0 = int(np.searchsorted(self._bld[1], s.min() - self._max_len))
        i1 = int(np.searchsorted(self._bld[1], s.max() + self.far))
        Ball = self._bld[:, i0:i1]
        Ball = Ball[:, Ball[2] > s.min()]
        split = np.searchsorted(lat[0], 0.0)
        for sd, cols in ((-1, slice(0, split)), (1, slice(split, Wd))):
            B = Ball[:, Ball[0] == sd]
            n = B.shape[1]
            if n == 0 or cols.stop <= cols.start:
                continue
            s0, s1, d, dep = (B[i][None, :, None] for i in range(1, 5))
            f, la = fwd[:, None, cols], lat[:, None, cols]
            sN, xN = s[:, None, None], x[:, None, None]
            facing = sd * la > 1e-4
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (sd * d - xN) / la  # front faces
                sh = sN + t * f
                t = np.where(facing & (t > 0.05) & (sh >= s0) & (sh < s1), t, np.inf)
                t2 = (s0 - sN) / f  # near side walls (fwd > 0 in the field of view)
                q = sd * (xN + t2 * la) - d
                t2 = np.where(facing & (t2 > 0.05) & (q >= 0) & (q <= dep), t2, np.inf)
            t_all = np.concatenate([t, t2], axis=1)  # (N, 2n, Wc)
            k = min(K, 2 * n)
            idx = np.empty((N, k, t_all.shape[2]), np.intp)  # the k nearest, nearest first
            for j in range(k):  # k argmins: much cheaper than a partition and a sort of 2n
                ij = np.argmin(t_all, axis=1)[:, None, :]
                idx[:, j : j + 1] = ij
                T[:, j : j + 1, cols] = np.take_along_axis(t_all, ij, 1)
                if j + 1 < k:
                    np.put_along_axis(t_all, ij, np.inf, 1)
            m = idx % n
            qs = np.take_along_axis(np.concatenate([sh, q], axis=1), idx, 1)
            b0, b1 = B[1][m], B[2][m]
            with np.errstate(invalid="ignore"):  # side walls repeat their building's facade
                U[:, :k, cols] = np.where(idx >= n, b0 + np.mod(qs, b1 - b0), qs)
            VT[:, :k, cols] = B[6][m]
            HH[:, :k, cols] = B[5][m]
        return T, U, VT, HH

    def _furniture_rows(self, b, top, k, fin) -> np.ndarray:
        """Rows ``[lo, hi)`` of each column outside which its furniture lookup falls in the
        transparent padding, (N, 2, W) int: the band-relative row ``top + b * k`` grows down
        the column, and bilinear reads stay clear of the band while it is below -1 or above
        ``rows`` (half a texel more margin on each side). Columns without furniture: an empty
        range (lo = hi)."""
        rows = self.world.bands["fur_l"].rows
        out = np.zeros((b.shape[0], 2, top.shape[1]), np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.where(fin, (-1.5 - top) / k, np.inf)
            hi = np.where(fin, (rows + 0.5 - top) / k, -np.inf)
        for n in range(b.shape[0]):
            bc = b[n, :, 0].astype(np.float64)
            out[n, 0] = np.searchsorted(bc, lo[n], side="left")
            out[n, 1] = np.searchsorted(bc, hi[n], side="right")
        np.maximum(out[:, 1], out[:, 0], out=out[:, 1])
        return out

    def cast(self, poses: list[Pose]) -> Geometry:
        world, res, K = self.world, W.RES_M, K_LAYERS
        H, Wd, N = self.intr.height, self.intr.width, len(poses)
        s = np.array([p.s for p in poses])
        x = np.array([p.x for p in poses])
        h = np.array([p.h for p in poses])
        yaw = np.array([p.yaw for p in poses])
        tp = np.tan(np.array([p.pitch for p in poses]))
        b = (self.b0[None, :] - tp[:, None]).astype(_F)[:, :, None]  # (N, H, 1)
        fwd = np.cos(yaw)[:, None] - self.a0[None, :] * np.sin(yaw)[:, None]
        lat = np.sin(yaw)[:, None] + self.a0[None, :] * np.cos(yaw)[:, None]
        c_lo = max(int(math.floor(world.col(s.min() - 4.0))), 0)
        c_hi = min(int(math.ceil(world.col(s.max() + self.far))) + 4, world.atlas_rgb.shape[1])
        T, U, VT, HH = self.wall_hits(s, x, fwd, lat)
        fin = np.isfinite(T)
        hN = h[:, None, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            thr = np.where(fin, (hN - HH) / T, np.inf)  # layer k covers b >= thr_k
            thr = np.minimum.accumulate(thr, axis=1).astype(_F)
            thr_g = np.maximum(
                np.where(fin[:, 0], h[:, None] / T[:, 0], 0.0), (h / self.far)[:, None]
            )
        # layers passed: K - (first layer whose roof is above the pixel); K = sky
        cnt = (b >= thr[:, 0:1]).view(np.uint8) + (b >= thr[:, 1:2]).view(np.uint8)
        cnt += (b >= thr[:, 2:3]).view(np.uint8)
        tab = np.empty((3, N, K + 1, Wd), _F)  # mapx, mapy at b = 0, depth t
        tab[0, :, :K] = (U - world.s_origin) / res - 0.5 - c_lo
        tab[1, :, :K] = VT - hN / res - 0.5
        tab[2, :, :K] = T
        tab[:, :, K] = np.array([1.0, 1.0, 0.0], _F)[:, None, None]  # sky: any texel, t = 0
        base = (np.arange(N, dtype=np.int32)[:, None, None] * (K + 1) + K) * Wd + self.cols[
            None, None, :
        ]
        flat = base - cnt.astype(np.int32) * np.int32(Wd)
        g = np.take(tab.reshape(3, -1), flat, axis=1)  # (3, N, H, W)
        mapx, t = g[0], g[2]
        mapy = g[1] + b * t * _F(1 / res)  # t = 0 on the sky (its texel: any)
        # ground, below the nearest wall's base
        r0 = int(np.searchsorted(self.b0, (h / self.far + tp).min()))
        if r0 < H:
            bg = b[:, r0:]
            tg = (h.astype(_F)[:, None, None]) / bg  # (N, Hg, 1)
            gm = bg > thr_g.astype(_F)[:, None, :]
            gb = world.bands["ground"]
            px = ((s - world.s_origin) / res - 0.5 - c_lo).astype(_F)[:, None, None] + tg * (
                fwd / res
            ).astype(_F)[:, None, :]
            py = (gb.row0 + (x + W.GROUND_HALF_M) / res - 0.5).astype(_F)[:, None, None] + tg * (
                lat / res
            ).astype(_F)[:, None, :]
            np.clip(py, gb.row0, gb.row0 + gb.rows - 1, out=py)
            np.copyto(mapx[:, r0:], px, where=gm)
            np.copyto(mapy[:, r0:], py, where=gm)
            np.copyto(t[:, r0:], np.broadcast_to(tg, gm.shape), where=gm)
        # furniture: the left band for columns < split, the right band for the others;
        # columns whose side differs between the poses (straight ahead) see none
        split = int(np.searchsorted(lat[0], 0.0))
        side = np.where(self.cols < split, -1, 1)[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            ft = np.where(side * lat > 1e-3, (side * W.FURNITURE_D_M - x[:, None]) / lat, np.inf)
        ft = np.where(ft > 0.05, ft, np.inf)
        ffin = np.isfinite(ft)
        ftz = np.where(ffin, ft, 0.0)
        fmx = np.where(ffin, (s[:, None] + ftz * fwd - world.s_origin) / res - 0.5 - c_lo, 1.0)
        top = np.where(ffin, world.bands["fur_l"].height_m / res - 0.5 - h[:, None] / res, -100.0)
        fmy = top.astype(_F)[:, None, :] + b * (ftz / res).astype(_F)[:, None, :]
        fmx = np.ascontiguousarray(np.broadcast_to(fmx.astype(_F)[:, None, :], fmy.shape))
        frows = self._furniture_rows(b, top, ftz / res, ffin)
        sky = t == 0
        np.copyto(t, np.inf, where=sky)
        NH = N * H
        return Geometry(
            mapx=mapx.reshape(NH, Wd),
            mapy=mapy.reshape(NH, Wd),
            t=t.reshape(NH, Wd),
            sky=sky.reshape(NH, Wd),
            fmx=fmx.reshape(NH, Wd),
            fmy=fmy.reshape(NH, Wd),
            ft=ft,
            frows=frows,
            c_lo=c_lo,
            c_hi=c_hi,
            b=b,
            fwd=fwd,
            lat=lat,
            split=split,
        )
