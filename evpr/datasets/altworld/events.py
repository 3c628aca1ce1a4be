"""The other world's event camera: thresholded log-frame differences, ESIM-style but coarser.

Unlike the simulator's DVS (:mod:`evpr.datasets.simulate.dvs`: photoreceptor low-pass,
crossing times interpolated between renders, refractory period, intensity-dependent shot
noise), this model compares each render's log intensity with every pixel's memorised level;
``n = floor(|diff| / C)`` events of that polarity are emitted at times drawn uniformly between
the two renders, and the level moves by ``n C``. Thresholds ``C`` vary per pixel (Gaussian);
background events are uniform in space and time at a fixed rate. No bandwidth, no dead time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evpr.events.types import EVENT_DTYPE


@dataclass(frozen=True)
class EventModel:
    """Attributes: ``c_on``, ``c_off`` mean thresholds (log units), ``c_sigma`` their
    per-pixel spread, ``noise_hz`` background events per pixel and second, ``eps`` the offset
    under the log (dark floor)."""

    c_on: float = 0.2
    c_off: float = 0.2
    c_sigma: float = 0.04
    noise_hz: float = 0.4
    eps: float = 0.02


class EventCamera:
    """One sensor (``width`` x ``height``) whose per-pixel thresholds come from ``seed``."""

    def __init__(self, width: int, height: int, model: EventModel = EventModel(), seed: int = 0):
        rng = np.random.default_rng([seed, 0xE7])
        self.w, self.h, self.model = width, height, model
        spread = rng.normal(0, model.c_sigma, (2, height, width))
        self.c_on = np.maximum(model.c_on + spread[0], 0.03).astype(np.float32)
        self.c_off = np.maximum(model.c_off + spread[1], 0.03).astype(np.float32)

    def log_frame(self, grey: np.ndarray) -> np.ndarray:
        return np.log(grey.astype(np.float32) + np.float32(self.model.eps))

    def burst(self, frames: list[tuple[int, np.ndarray]], rng: np.random.Generator) -> np.ndarray:
        """Events (``EVENT_DTYPE``, time-sorted) of renders ``frames`` = ``[(t_us, grey (H, W)
        linear intensity)]`` in time order; the first sets the memorised levels (plus a
        random phase within one threshold, as after a long drive)."""
        t_prev, first = frames[0]
        level = self.log_frame(first) + rng.uniform(-1, 1, first.shape).astype(np.float32) * (
            self.c_off * 0.5
        )
        chunks = []
        for t, grey in frames[1:]:
            now = self.log_frame(grey)
            diff = now - level
            for pol, c in ((1, self.c_on), (0, self.c_off)):
                n = np.floor((diff if pol else -diff) / c).astype(np.int64)
                n = np.clip(n, 0, 8)
                ys, xs = np.nonzero(n)
                if len(ys):
                    reps = n[ys, xs]
                    ev = np.empty(int(reps.sum()), EVENT_DTYPE)
                    ev["x"], ev["y"] = np.repeat(xs, reps), np.repeat(ys, reps)
                    ev["t"] = rng.integers(t_prev + 1, t + 1, len(ev))
                    ev["p"] = pol
                    chunks.append(ev)
                    step = n * c * (1 if pol else -1)
                    level += step
            t_prev = t
        t0, t1 = frames[0][0], frames[-1][0]
        k = rng.poisson(self.model.noise_hz * self.w * self.h * (t1 - t0) * 1e-6)
        noise = np.empty(k, EVENT_DTYPE)
        noise["x"], noise["y"] = rng.integers(0, self.w, k), rng.integers(0, self.h, k)
        noise["t"], noise["p"] = rng.integers(t0 + 1, t1 + 1, k), rng.integers(0, 2, k)
        chunks.append(noise)
        ev = np.concatenate(chunks)
        return ev[np.argsort(ev["t"], kind="stable")]
