"""Frame cameras: the consumer camera (640 x 480, good) and the DAVIS346 APS (346 x 260, poor).

Linear radiance becomes an 8-bit BGR image the way a sensor and its pipeline make one:
auto-exposure meters the scene and picks an exposure time (up to the frame period) and then
an analogue gain; the exposure integrates the scene over time (the render is warped along
the car's motion during the exposure: motion blur at night); photo-electrons get shot noise,
read noise and, for the APS, fixed-pattern noise; pixels clip at the full well and the excess blooms into a halo (lamps,
lit windows, a low sun); a tone curve maps to 8 bits. At night exposure and gain run out:
the image is dark, noisy and blurred, its highlights clip, its shadows crush to black.

The DAVIS APS has a smaller full well, more read noise, column and pixel fixed pattern,
weaker colour (the DAVIS346 colour filter) and a lower gain ceiling than the consumer camera.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class CameraSpec:
    """A frame camera.

    Attributes:
        name: ``rgb`` (consumer) or ``aps`` (DAVIS).
        width, height: pixels; hfov_deg: horizontal field of view.
        mount_dx: lateral offset of the camera on the car, metres (+ right).
        exposure_min_us, exposure_max_us: auto-exposure range (max: the frame period).
        gain_max: analogue gain ceiling (1 = base ISO).
        full_well: electrons at saturation; read_noise: electrons rms.
        sensitivity: electrons per second per unit radiance at base gain.
        target: auto-exposure target, mean signal as a fraction of full scale.
        saturation: colour saturation (1 = scene colours).
        fpn_col, fpn_pix: column offset and pixel gain fixed-pattern noise (fractions).
        bloom: fraction of the clipped excess that spreads into the halo.
        gamma: tone-curve exponent.
        wb: white-balance gains of the red, green and blue channels (1: neutral).
        blur_px: optical blur, Gaussian sigma in pixels (0: none; motion blur is apart).
        k1: radial lens distortion: the pixel at normalised radius ``r`` (1 at the corners)
            shows the pinhole render at ``r (1 + k1 r^2)`` (0: none).
        jpeg_quality: the camera's own JPEG compression (None: none).

    The last four are the domain-randomisation knobs (:mod:`evpr.datasets.simulate.randomise`);
    at their defaults the pipeline is the one every route before them was made with.
    """

    name: str
    width: int
    height: int
    hfov_deg: float
    mount_dx: float
    exposure_min_us: float
    exposure_max_us: float
    gain_max: float
    full_well: float
    read_noise: float
    sensitivity: float
    target: float = 0.2
    saturation: float = 1.0
    fpn_col: float = 0.0
    fpn_pix: float = 0.0
    bloom: float = 0.02
    gamma: float = 1 / 2.2
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    blur_px: float = 0.0
    k1: float = 0.0
    jpeg_quality: int | None = None


CONSUMER = CameraSpec(
    name="rgb",
    width=640,
    height=480,
    hfov_deg=72.0,
    mount_dx=0.12,
    exposure_min_us=20.0,
    exposure_max_us=33_000.0,
    gain_max=6.0,  # its auto-exposure stops there: night video stays dark
    full_well=12_000.0,
    read_noise=2.5,
    sensitivity=2.5e3,
    bloom=0.012,
)
DAVIS_APS = CameraSpec(
    name="aps",
    width=346,
    height=260,
    hfov_deg=70.0,
    mount_dx=0.0,
    exposure_min_us=50.0,
    exposure_max_us=40_000.0,
    gain_max=3.0,
    full_well=7_000.0,
    read_noise=12.0,
    sensitivity=3.0e3,
    saturation=0.55,
    fpn_col=0.004,
    fpn_pix=0.01,
    bloom=0.025,
)
CAMERAS = {c.name: c for c in (CONSUMER, DAVIS_APS)}
MAX_BLUR_TAPS = 8


class Camera:
    """A camera instance: its fixed pattern and a bank of noise drawn from ``seed``."""

    def __init__(self, spec: CameraSpec, seed: int = 0):
        self.spec = spec
        rng = np.random.default_rng([seed, 0xCA, spec.width])
        h, w = spec.height, spec.width
        self.col_fpn = (
            rng.normal(0, spec.fpn_col, (1, w, 1)) if spec.fpn_col else np.zeros((1, w, 1))
        ).astype(np.float32)
        self.pix_fpn = (
            (1 + rng.normal(0, spec.fpn_pix, (h, w, 1))).astype(np.float32)
            if spec.fpn_pix
            else None
        )
        yy, xx = np.mgrid[0:h, 0:w]
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        self.vignette = (1 - 0.25 * r2).astype(np.float32)[..., None]
        gm = self.vignette * (self.pix_fpn if self.pix_fpn is not None else 1)
        self._gain_map = np.ascontiguousarray(np.broadcast_to(gm, (h, w, 3))).reshape(h, w * 3)
        self._col_fpn = np.repeat(self.col_fpn.reshape(1, w), 3, axis=1)  # (1, W * 3)
        self._bank = rng.standard_normal(2 * h * w * 3 + 4096).astype(np.float32)
        self._y, self._x = (a.astype(np.float32) for a in np.mgrid[0:h, 0:w])
        self._u, self._v = self._x - np.float32((w - 1) / 2), self._y - np.float32((h - 1) / 2)
        if spec.k1:
            k = np.float32(1 + spec.k1 * r2)
            self._lens = (
                np.float32((w - 1) / 2) + self._u * k,
                np.float32((h - 1) / 2) + self._v * k,
            )

    def with_white_balance(self, wb: tuple[float, float, float]) -> Camera:
        """The same camera (its fixed pattern, noise bank and lens shared, not rebuilt) set to
        another white balance."""
        other = copy.copy(self)
        other.spec = replace(self.spec, wb=tuple(wb))
        return other

    def optics(self, radiance: np.ndarray) -> np.ndarray:
        """The radiance (H, W, 3) through the lens and the colour filter: distortion, optical
        blur and white balance (each only where the spec asks for it)."""
        s, L = self.spec, radiance
        if s.k1:
            L = cv2.remap(L, *self._lens, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if s.blur_px > 0:
            L = cv2.GaussianBlur(L, (0, 0), float(s.blur_px))
        if tuple(s.wb) != (1.0, 1.0, 1.0):
            L = L * np.asarray(s.wb, dtype=np.float32)
        return L

    def _noise(self, rng: np.random.Generator) -> np.ndarray:
        """A (H, W, 3) standard-normal field: a random window of the noise bank."""
        n = self.spec.height * self.spec.width * 3
        o = int(rng.integers(0, self._bank.size - n))
        return self._bank[o : o + n].reshape(self.spec.height, self.spec.width, 3)

    def auto_exposure(self, mean_radiance: float) -> tuple[float, float]:
        """Exposure time (us) and gain putting a scene of (metered) radiance ``mean_radiance``
        at ``target`` of full scale: the longest exposure first, then gain, both bounded."""
        s = self.spec
        need = (
            s.target * s.full_well / (s.sensitivity * max(mean_radiance, 1e-9))
        )  # seconds at gain 1
        exp_us = float(np.clip(need * 1e6, s.exposure_min_us, s.exposure_max_us))
        gain = float(np.clip(need * 1e6 / exp_us, 1.0, s.gain_max))
        return exp_us, gain

    def motion_blur(self, L: np.ndarray, depth: np.ndarray, start, end) -> np.ndarray:
        """Integrate a render of the mid-exposure pose over the exposure ``start``..``end``
        (two :class:`~evpr.datasets.simulate.geometry.Pose`).

        Each pixel is displaced by the car's motion during the exposure: forward travel
        ``ds`` moves a point at depth ``Z`` radially by ``(u, v) * ds / Z`` (``u, v`` from the
        principal point; nothing for the sky), yaw and pitch shift the image by ``f * dangle``.
        The exposure is the average of the render warped to evenly spaced instants (as many
        as needed for steps of about one pixel, at most :data:`MAX_BLUR_TAPS`).

        Args:
            L: float32 (H, W, 3) radiance at the middle of the exposure; depth: (H, W) metres.
        """
        h, w = L.shape[:2]
        f = (w / 2) / math.tan(math.radians(self.spec.hfov_deg) / 2)
        with np.errstate(divide="ignore"):
            k = np.float32(end.s - start.s) / np.maximum(depth, np.float32(0.5))  # 0 on the sky
        dx = self._u * k + np.float32(-f * (end.yaw - start.yaw))
        dy = self._v * k + np.float32(f * (end.pitch - start.pitch))
        reach = float(np.sqrt(dx * dx + dy * dy).max())
        taps = int(min(MAX_BLUR_TAPS, math.ceil(reach)))
        if taps <= 1:
            return L
        acc = np.zeros_like(L)
        for i in range(taps):
            tau = np.float32((i + 0.5) / taps - 0.5)
            acc += cv2.remap(
                L,
                self._x - tau * dx,
                self._y - tau * dy,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
        return acc * np.float32(1 / taps)

    def expose(
        self, radiance: np.ndarray, exposure_us: float, gain: float, rng: np.random.Generator
    ) -> np.ndarray:
        """uint8 BGR (H, W, 3) image of the linear RGB radiance (H, W, 3) over the exposure."""
        s = self.spec
        h, w = s.height, s.width
        radiance = self.optics(radiance)
        e = radiance.reshape(h, w * 3) * self._gain_map  # electrons (vignetting, pixel FPN)
        e *= np.float32(s.sensitivity * exposure_us * 1e-6)
        fw = np.float32(s.full_well)
        excess = np.maximum(e - fw, 0)
        np.minimum(e, fw, out=e)
        if excess.max() > 0:  # bloom: the clipped excess spreads into halos (at 1/4 resolution)
            small = cv2.resize(
                excess.reshape(h, w, 3), (w // 4, h // 4), interpolation=cv2.INTER_AREA
            )
            k = s.width / 640 / 4
            halo = cv2.GaussianBlur(small, (0, 0), 2.5 * k) * np.float32(s.bloom * 20)
            halo += cv2.GaussianBlur(small, (0, 0), 12 * k) * np.float32(s.bloom * 4)
            e += cv2.resize(halo, (w, h), interpolation=cv2.INTER_LINEAR).reshape(h, w * 3)
            np.minimum(e, fw, out=e)
        noise = self._noise(rng).reshape(h, w * 3)
        e += np.sqrt(e + np.float32(s.read_noise**2)) * noise  # shot + read noise
        dn = e * np.float32(gain / s.full_well) + self._col_fpn
        dn = dn.reshape(h, w, 3)
        if s.saturation != 1.0:
            y = cv2.cvtColor(dn, cv2.COLOR_RGB2GRAY)[..., None]
            dn = y + np.float32(s.saturation) * (dn - y)
        np.clip(dn, 0, 1, out=dn)
        out = cv2.pow(dn, s.gamma) * np.float32(255)
        bgr = cv2.cvtColor(out.astype(np.uint8), cv2.COLOR_RGB2BGR)
        if s.jpeg_quality is not None:  # the camera's own compression
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(s.jpeg_quality)])
            bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return bgr
