"""Hot pixels: pixels that fire far more often than their neighbourhood.

Event sensors have a few "hot" pixels that fire continuously whatever the scene (the DAVIS346
recordings of Brisbane-Event-VPR have them). In an edge image (Brebion et al. 2021) a hot pixel
is an edge in every window; if it has an edge neighbour it survives denoising and pulls the
distance surface towards 0 around it. This optional filter finds them from event counts over a
recording (or a window) and drops their events.

Rule (:class:`HotPixelConfig`), with ``c`` the per-pixel event count and ``m`` the median of the
counts in the ``size x size`` neighbourhood centred on the pixel (the pixel included; the
border replicated):

    hot  <=>  c >= min_count  and  c > factor * m

Defaults: ``size = 5``, ``factor = 10``, ``min_count = 20``. Including the pixel in a 5x5
median keeps the rule robust to clusters of up to 12 hot pixels. ``min_count`` keeps a single
short window from flagging ordinary edge pixels, which fire a few times as an edge passes; a
pixel alone in a silent neighbourhood (``m = 0``) is hot once it reaches ``min_count``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from evpr.core.errors import EventValidationError, EvprError

log = logging.getLogger(__name__)


class HotPixelConfigError(EvprError):
    """A hot-pixel threshold is out of its range."""


@dataclass(frozen=True)
class HotPixelConfig:
    """Thresholds of the hot-pixel rule (see the module docstring).

    Attributes:
        size: neighbourhood side, 3 or 5 pixels.
        factor: a pixel is hot when its count exceeds ``factor`` x the neighbourhood median.
        min_count: and when its count is at least this many events.
    """

    size: int = 5
    factor: float = 10.0
    min_count: int = 20

    def __post_init__(self) -> None:
        if self.size not in (3, 5):
            raise HotPixelConfigError(f"size must be 3 or 5, got {self.size}")
        if not (math.isfinite(self.factor) and self.factor >= 1):
            raise HotPixelConfigError(f"factor must be >= 1, got {self.factor}")
        if int(self.min_count) != self.min_count or self.min_count < 1:
            raise HotPixelConfigError(f"min_count must be a positive integer, got {self.min_count}")


def pixel_counts(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """Events per pixel: int64 (height, width)."""
    if events.size and (int(events["x"].max()) >= width or int(events["y"].max()) >= height):
        raise EventValidationError(f"events outside the {width}x{height} sensor")
    flat = events["y"].astype(np.intp) * width + events["x"]
    return np.bincount(flat, minlength=width * height).reshape(height, width)


def hot_pixel_mask(counts: np.ndarray, config: HotPixelConfig = HotPixelConfig()) -> np.ndarray:
    """Boolean (H, W): True on hot pixels, from per-pixel event counts (H, W)."""
    c = counts.astype(np.float32)  # exact for counts below 2**24
    median = cv2.medianBlur(c, config.size)
    return (counts >= config.min_count) & (c > np.float32(config.factor) * median)


def find_hot_pixels(
    events: np.ndarray, width: int, height: int, config: HotPixelConfig = HotPixelConfig()
) -> np.ndarray:
    """The hot pixels of ``events``: int64 (K, 2) of ``(x, y)``, sorted by y then x."""
    ys, xs = np.nonzero(hot_pixel_mask(pixel_counts(events, width, height), config))
    return np.stack([xs, ys], axis=1).astype(np.int64)


def drop_pixels(events: np.ndarray, width: int, height: int, pixels: np.ndarray) -> np.ndarray:
    """``events`` without those at the given pixels (K, 2) of ``(x, y)``; order kept."""
    pixels = np.asarray(pixels, dtype=np.int64).reshape(-1, 2)
    if pixels.size == 0:
        return events
    bad = np.zeros(width * height, dtype=bool)
    bad[pixels[:, 1] * width + pixels[:, 0]] = True
    flat = events["y"].astype(np.intp) * width + events["x"]
    return events[~bad[flat]]


def filter_hot_pixels(
    events: np.ndarray,
    width: int,
    height: int,
    config: HotPixelConfig = HotPixelConfig(),
    hot: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Drop the events of hot pixels.

    Args:
        events: canonical structured array (N,).
        width, height: sensor geometry, pixels.
        config: thresholds, used when ``hot`` is None.
        hot: (K, 2) ``(x, y)`` hot pixels found earlier (e.g. over the whole recording, to
            filter each of its windows); None finds them in ``events``.

    Returns:
        ``(filtered events (M,), hot pixels (K, 2) of (x, y))``.
    """
    if hot is None:
        hot = find_hot_pixels(events, width, height, config)
    filtered = drop_pixels(events, width, height, hot)
    if len(hot):
        log.debug("dropped %d events of %d hot pixels", events.size - filtered.size, len(hot))
    return filtered, hot
