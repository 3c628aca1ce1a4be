"""The paper's event frame: a distance surface over the edges of a 25 ms window of events.

Ji et al. (Sec. III-B, IV-A) accumulate the events of a temporal window of ``Delta T = 25 ms``
into an event frame "following the steps described in" Brebion et al. 2021 (V. Brebion,
J. Moreau, F. Davoine, "Real-Time Optical Flow for Vehicular Perception With Low- and
High-Resolution Event Cameras", IEEE T-ITS 2021). Those steps, each a pure numpy/OpenCV function
over the canonical structured array (:data:`evpr.events.types.EVENT_DTYPE`), are:

1. :func:`select_window` -- the events with ``t_end - window_us < t <= t_end``; polarity ignored.
2. :func:`edge_image` -- 1 where at least one event fell, else 0.
3. :func:`denoise` -- an edge pixel with fewer than ``N_d`` edge 4-neighbours is removed.
4. :func:`fill` -- a non-edge pixel with at least ``N_f`` edge 4-neighbours becomes an edge.
5. :func:`distance_transform` -- exact Euclidean distance to the nearest edge pixel.
6. :func:`formulate` -- the negated exponential ``255 * (1 - exp(-d / alpha))`` (or Brebion's
   ``linear_bound`` / ``logarithmic`` alternatives), rounded to uint8.

Pixels on the 1-px image border are never changed by steps 3 and 4. :func:`event_frame` runs
all six. See ``docs/event-frame.md``.
"""

from __future__ import annotations

import bisect
import logging
import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from evpr.core.errors import EmptyWindowError, EventValidationError, EvprError

log = logging.getLogger(__name__)

FORMULATIONS = ("exponential", "linear_bound", "logarithmic")


class FrameConfigError(EvprError):
    """A frame parameter is out of its range."""


@dataclass(frozen=True)
class FrameConfig:
    """Parameters of the event frame; the defaults are the paper's values.

    Attributes:
        window_us: temporal window ``Delta T`` in microseconds (Ji et al. Sec. IV-A: 25 ms).
        n_denoise: ``N_d``; an edge pixel with fewer edge 4-neighbours is removed
            (Brebion et al.: 1 for the noisy DAVIS346 recordings; 0 disables denoising).
        n_fill: ``N_f``; a non-edge pixel with at least this many edge 4-neighbours becomes an
            edge (Brebion et al.: 4 for DAVIS346; 5 disables filling).
        formulation: ``"exponential"`` (Brebion's negated exponential, the paper's),
            ``"linear_bound"`` (``min(d, b) / b * 255``) or ``"logarithmic"``
            (``ln(1 + min(d, b)) / ln(1 + b) * 255``).
        alpha: spreading parameter of the exponential in pixels; Brebion et al. take
            ``alpha = d_sat / 5.541`` (``-ln(1/255) = 5.541``) with ``d_sat = 6 px``.
        linear_bound_px: the bound ``b`` of the linear formulation, pixels.
        log_bound_px: the saturation distance ``b`` of the logarithmic formulation, pixels.
    """

    window_us: int = 25_000
    n_denoise: int = 1
    n_fill: int = 4
    formulation: str = "exponential"
    alpha: float = 6 / 5.541
    linear_bound_px: float = 6.0
    log_bound_px: float = 6.0

    def __post_init__(self) -> None:
        if int(self.window_us) != self.window_us or self.window_us <= 0:
            raise FrameConfigError(f"window_us must be a positive integer, got {self.window_us}")
        if self.n_denoise not in range(0, 5):
            raise FrameConfigError(f"n_denoise must be in 0..4 (0 disables), got {self.n_denoise}")
        if self.n_fill not in range(1, 6):
            raise FrameConfigError(f"n_fill must be in 1..5 (5 disables), got {self.n_fill}")
        if self.formulation not in FORMULATIONS:
            raise FrameConfigError(
                f"formulation must be one of {', '.join(FORMULATIONS)}, got {self.formulation!r}"
            )
        for name in ("alpha", "linear_bound_px", "log_bound_px"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise FrameConfigError(f"{name} must be a positive number, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FrameConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise FrameConfigError(f"unknown frame parameter(s): {', '.join(unknown)}")
        return cls(**data)


# --- step 1 -------------------------------------------------------------------------------


def select_window(events: np.ndarray, window_us: int, t_end_us: int | None = None) -> np.ndarray:
    """Step 1: the events with ``t_end_us - window_us < t <= t_end_us`` (a view, no copy).

    Args:
        events: canonical structured array (N,), sorted by ``t`` (binary search relies on it).
        window_us: window length in microseconds.
        t_end_us: end of the window (inclusive); defaults to the last event's timestamp.
    """
    t = events["t"]  # a strided view: np.searchsorted would copy it, bisect does not
    if t_end_us is None:
        if t.size == 0:
            return events
        t_end_us = int(t[-1])
    lo = bisect.bisect_right(t, t_end_us - window_us)
    hi = bisect.bisect_right(t, t_end_us, lo=lo)
    return events[lo:hi]


# --- step 2 -------------------------------------------------------------------------------


def edge_image(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """Step 2: uint8 (height, width), 1 where at least one event fell, 0 elsewhere.

    Polarity and multiplicity are ignored. Coordinates must lie inside the sensor.
    """
    flat = events["y"].astype(np.intp)
    flat *= width
    flat += events["x"]
    img = np.zeros(height * width, dtype=np.uint8)
    img[flat] = 1
    return img.reshape(height, width)


# --- steps 3 and 4 ------------------------------------------------------------------------


def _binary(edges: np.ndarray) -> np.ndarray:
    """``edges`` as uint8 0/1 (a view when it already is uint8 or bool)."""
    edges = np.asarray(edges)
    if edges.ndim != 2:
        raise ValueError(f"an edge image is 2-D (H, W), got shape {edges.shape}")
    if edges.dtype == np.bool_:
        return edges.view(np.uint8)
    if edges.dtype == np.uint8 and edges.max(initial=0) <= 1:
        return edges
    return (edges != 0).view(np.uint8)


def neighbour_count(edges: np.ndarray) -> np.ndarray:
    """Number of edge pixels among the 4 direct neighbours, for interior pixels only.

    Args:
        edges: uint8 (H, W) of 0/1.

    Returns:
        uint8 (H-2, W-2): the count for pixel ``(y+1, x+1)`` at ``[y, x]``.
    """
    edges = _binary(edges)
    count = edges[:-2, 1:-1] + edges[2:, 1:-1]
    count += edges[1:-1, :-2]
    count += edges[1:-1, 2:]
    return count


def denoise(edges: np.ndarray, n_denoise: int = 1) -> np.ndarray:
    """Step 3 (Brebion et al., Alg. 1): drop edge pixels with fewer than ``n_denoise`` edge
    4-neighbours in ``edges``. Border pixels are kept as they are.

    Args:
        edges: (H, W), nonzero on edges (not modified).
        n_denoise: ``N_d``; 0 returns a copy.

    Returns:
        uint8 (H, W) of 0/1.
    """
    edges = _binary(edges)
    out = edges.copy()
    if n_denoise <= 0 or edges.shape[0] < 3 or edges.shape[1] < 3:
        return out
    keep = neighbour_count(edges) >= n_denoise
    inner = out[1:-1, 1:-1]
    inner &= keep.view(np.uint8)
    return out


def fill(edges: np.ndarray, n_fill: int = 4) -> np.ndarray:
    """Step 4 (Brebion et al., Alg. 2): a non-edge pixel with at least ``n_fill`` edge
    4-neighbours in ``edges`` becomes an edge. Border pixels are kept as they are.

    Args:
        edges: (H, W), nonzero on edges: the denoised edge image (not modified).
        n_fill: ``N_f``; 5 (or more) returns a copy.

    Returns:
        uint8 (H, W) of 0/1.
    """
    edges = _binary(edges)
    out = edges.copy()
    if n_fill > 4 or edges.shape[0] < 3 or edges.shape[1] < 3:
        return out
    add = neighbour_count(edges) >= n_fill
    inner = out[1:-1, 1:-1]
    inner |= add.view(np.uint8)
    return out


# --- step 5 -------------------------------------------------------------------------------


def distance_transform(edges: np.ndarray) -> np.ndarray:
    """Step 5: exact Euclidean distance (pixels) from every pixel to the nearest edge pixel.

    OpenCV's ``DIST_L2`` with ``DIST_MASK_PRECISE`` is the exact (Felzenszwalb) transform;
    the tests check it against ``scipy.ndimage.distance_transform_edt``.

    Args:
        edges: uint8 (H, W), nonzero on edges.

    Returns:
        float32 (H, W), 0 on edges.

    Raises:
        EmptyWindowError: there is no edge pixel to measure from.
    """
    if not edges.any():
        raise EmptyWindowError("the edge image has no edge pixel: no distance surface")
    background = (edges == 0).view(np.uint8)
    return cv2.distanceTransform(background, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


# --- step 6 -------------------------------------------------------------------------------


def _surface(d: np.ndarray, config: FrameConfig) -> np.ndarray:
    """The formulation's value in [0, 1] for distances ``d`` (float64)."""
    if config.formulation == "exponential":
        return 1.0 - np.exp(-d / config.alpha)
    if config.formulation == "linear_bound":
        return np.minimum(d, config.linear_bound_px) / config.linear_bound_px
    b = config.log_bound_px
    return np.log1p(np.minimum(d, b)) / math.log1p(b)


def formulate(distance: np.ndarray, config: FrameConfig = FrameConfig()) -> np.ndarray:
    """Step 6: ``uint8(round(min(255 * s(d), 255)))``; 0 on edges, towards 255 far from them.

    ``s`` is ``1 - exp(-d / alpha)`` (exponential), ``min(d, b) / b`` (linear_bound) or
    ``ln(1 + min(d, b)) / ln(1 + b)`` (logarithmic). Rounding is to nearest, ties to even
    (``np.rint``).

    Args:
        distance: float (H, W), distances in pixels.
        config: which formulation and its parameter.

    Returns:
        uint8 (H, W).
    """
    s = _surface(np.asarray(distance, dtype=np.float64), config)
    return np.rint(np.minimum(255.0 * s, 255.0)).astype(np.uint8)


def truncated_squared_distance(edges: np.ndarray, radius: int) -> np.ndarray:
    """Exact squared Euclidean distance to the nearest edge pixel, up to ``radius`` pixels.

    The two passes of the exact separable transform (Felzenszwalb & Huttenlocher 2012),
    restricted to a window of ``radius``: the vertical distance ``g`` to the nearest edge in
    the same column (capped at ``radius + 1``), then ``min_dx (dx^2 + g(x + dx)^2)`` for
    ``|dx| <= radius``. Where the true squared distance ``D^2 <= radius^2`` the result equals
    it; elsewhere it is larger than ``radius^2`` (but not ``D^2``). All in uint8 slicing ops,
    several times faster than :func:`distance_transform` for the small radii the
    formulations need (they saturate at 6-7 px).

    Args:
        edges: (H, W), nonzero on edges.
        radius: 1..10 pixels.

    Returns:
        uint8 (H, W).
    """
    if not 1 <= radius <= 10:
        raise ValueError(f"radius must be in 1..10, got {radius}")
    edges = _binary(edges)
    h, w = edges.shape
    # column pass: reach[y, x] counts k in 0..radius with an edge within k rows of y
    seen = edges.copy()
    reach = edges.copy()
    for k in range(1, radius + 1):
        if k < h:
            seen[:-k] |= edges[k:]
            seen[k:] |= edges[:-k]
        reach += seen
    g = np.uint8(radius + 1) - reach
    g *= g  # g^2 <= 121
    # row pass, over g^2 padded left and right with a value that never wins
    pad = np.full((h, w + 2 * radius), 255 - radius * radius, dtype=np.uint8)
    pad[:, radius : radius + w] = g
    out = g.copy()
    for dx in range(1, radius + 1):
        cand = np.minimum(
            pad[:, radius - dx : radius - dx + w], pad[:, radius + dx : radius + dx + w]
        )
        cand += dx * dx
        np.minimum(out, cand, out=out)
    return out


@lru_cache(maxsize=32)
def _saturation_plan(config: FrameConfig) -> tuple[np.ndarray, int] | None:
    """The formulation tabulated over squared distances 0..255 and the radius past which it is
    255, or None when that radius exceeds 10 px (then the exact transform is used)."""
    lut = formulate(np.sqrt(np.arange(256, dtype=np.float64)), config)
    saturated = np.flatnonzero(lut == 255)
    if saturated.size == 0 or not np.all(lut[saturated[0] :] == 255):
        return None
    radius = math.isqrt(int(saturated[0]) - 1) + 1  # ceil(sqrt(n_sat)), n_sat >= 1
    return (lut, radius) if radius <= 10 else None


def _formulate_edges(edges: np.ndarray, config: FrameConfig) -> np.ndarray:
    """Steps 5 and 6 together, identical to ``formulate(distance_transform(edges), config)``.

    An exact Euclidean distance on the pixel grid is ``sqrt(n)`` for an integer ``n``, and every
    formulation with the paper's parameters is 255 from ``n = 46`` on, so the frame is a table
    lookup on the squared distance truncated at that radius (:func:`truncated_squared_distance`).
    """
    plan = _saturation_plan(config)
    if plan is None:
        return formulate(distance_transform(edges), config)
    lut, radius = plan
    return cv2.LUT(truncated_squared_distance(edges, radius), lut)


# --- all steps ----------------------------------------------------------------------------


def event_frame(
    events: np.ndarray,
    width: int,
    height: int,
    config: FrameConfig = FrameConfig(),
    t_end_us: int | None = None,
) -> np.ndarray:
    """The paper's event frame of the window ending at ``t_end_us``.

    Args:
        events: canonical structured array (N,), sorted by ``t``, coordinates inside the
            ``width`` x ``height`` sensor.
        width, height: sensor geometry in pixels.
        config: frame parameters (defaults: the paper's).
        t_end_us: end of the window (inclusive), microseconds; defaults to the last event.

    Returns:
        uint8 (height, width): 0 on edges, towards 255 far from them.

    Raises:
        EmptyWindowError: the window holds no events, or none survive denoising.
        EventValidationError: an event lies outside the sensor.
    """
    window = select_window(events, config.window_us, t_end_us)
    if window.size == 0:
        end = "the last event" if t_end_us is None else f"{t_end_us} us"
        raise EmptyWindowError(
            f"no events in the {config.window_us} us window ending at {end} "
            f"({events.size} events in all)"
        )
    xmax, ymax = int(window["x"].max()), int(window["y"].max())
    if xmax >= width or ymax >= height:
        raise EventValidationError(
            f"events outside the {width}x{height} sensor (max x={xmax}, max y={ymax})"
        )
    edges = edge_image(window, width, height)
    clean = denoise(edges, config.n_denoise)
    if not clean.any():
        raise EmptyWindowError(
            f"none of the {int(edges.sum())} edge pixels of the window ({window.size} events) "
            f"survive denoising (n_denoise={config.n_denoise})"
        )
    filled = fill(clean, config.n_fill)
    return _formulate_edges(filled, config)
