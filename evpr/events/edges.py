"""The edge check: are a database image's edges where the query's events are?

A re-ranking score that needs no training. Events carry no colour, so two places whose
buildings differ in paint but not in outline give the descriptor look-alikes; their edges
are not in the same place. The check measures that on the paper's own query representation,
the distance surface (Sec. III-B): the *edge cost* of a candidate is the mean distance, in
pixels of a grid ``downsample`` times coarser than the event frame's, from each Canny edge
pixel of the candidate image to the nearest event edge of the query frame, capped at
``cap_px`` and minimised over small shifts (the query is up to the radius away from the
database image, so its view is a little off). Low is good. It is the directed chamfer
distance (Barrow et al. 1977; Borgefors 1988) from the image's edges to the events.
Not in Ji et al.; measured in docs/training.md ("The edge check").

Shapes: event frames are uint8 (H, W) distance surfaces on the frame grid (W x H, e.g. the
DAVIS346's 346 x 260), with 0 on the event edges (every formulation of
:func:`evpr.events.frame.formulate` maps distance 0 to 0); images are BGR uint8 of any size,
resized to the frame grid first (the two cameras have about the same field of view). Edge maps
are bool (h, w) on the check's grid, ``(W // downsample, H // downsample)``.

Numpy and OpenCV only: the index builder, the service, evaluation and training share it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

from evpr.core.errors import EvprError


class EdgeConfigError(EvprError):
    """An edge-check parameter is out of its range."""


@dataclass(frozen=True)
class EdgeConfig:
    """Parameters of the edge check (chosen once, a priori, on the demo route; not tuned).

    Attributes:
        downsample: the check's grid is the event frame grid divided by this (173 x 130 for
            the DAVIS346): an edge pixel of the grid is any edge in its block.
        canny_low, canny_high: hysteresis thresholds of OpenCV's Canny on the grey image.
        blur_px: Gaussian blur (odd kernel size in pixels) before Canny; 1 disables it.
        cap_px: distances are capped here (grid pixels), so one far edge cannot dominate.
        shifts_x, shifts_y: grid-pixel offsets of the candidate's edges searched for the best
            alignment (the minimum over all pairs is taken).
    """

    downsample: int = 2
    canny_low: int = 40
    canny_high: int = 120
    blur_px: int = 3
    cap_px: float = 8.0
    shifts_x: tuple[int, ...] = (-4, -2, 0, 2, 4)
    shifts_y: tuple[int, ...] = (-2, 0, 2)

    def __post_init__(self) -> None:
        if int(self.downsample) != self.downsample or self.downsample < 1:
            raise EdgeConfigError(f"downsample must be an integer >= 1, got {self.downsample}")
        if not 0 <= self.canny_low <= self.canny_high:
            raise EdgeConfigError(
                f"need 0 <= canny_low <= canny_high, got {self.canny_low}, {self.canny_high}"
            )
        if self.blur_px < 1 or self.blur_px % 2 == 0:
            raise EdgeConfigError(f"blur_px must be odd and >= 1, got {self.blur_px}")
        if not self.cap_px > 0:
            raise EdgeConfigError(f"cap_px must be > 0, got {self.cap_px}")
        for name in ("shifts_x", "shifts_y"):
            v = getattr(self, name)
            if not v or any(int(s) != s for s in v):
                raise EdgeConfigError(f"{name} must be a non-empty list of integers, got {v}")
            object.__setattr__(self, name, tuple(int(s) for s in v))

    @property
    def margin(self) -> int:
        """The largest shift, in grid pixels."""
        return max(abs(s) for s in (*self.shifts_x, *self.shifts_y))

    def grid(self, frame_width: int, frame_height: int) -> tuple[int, int]:
        """``(width, height)`` of the check's grid for an event frame grid."""
        return max(1, int(frame_width) // self.downsample), max(
            1, int(frame_height) // self.downsample
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["shifts_x"], d["shifts_y"] = list(self.shifts_x), list(self.shifts_y)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EdgeConfig:
        """From :meth:`to_dict`'s output; unknown keys are an error (a newer format)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise EdgeConfigError(f"unknown edge-check parameters: {', '.join(sorted(unknown))}")
        kw = dict(d)
        for name in ("shifts_x", "shifts_y"):
            if name in kw:
                kw[name] = tuple(kw[name])
        return cls(**kw)


def _shrink(mask: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """bool mask -> bool on ``grid`` (w, h): a cell is set if any pixel of its block is."""
    w, h = grid
    if mask.shape == (h, w):
        return mask.astype(bool, copy=False)
    return cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0


def frame_edges(frame: np.ndarray, config: EdgeConfig = EdgeConfig()) -> np.ndarray:
    """The event edges of a distance-surface frame uint8 (H, W): bool (H // d, W // d)."""
    f = np.asarray(frame)
    if f.ndim != 2:
        raise EdgeConfigError(f"an event frame is (H, W), got shape {f.shape}")
    return _shrink(f == 0, config.grid(f.shape[1], f.shape[0]))


def image_edges(
    image: np.ndarray, frame_grid: tuple[int, int], config: EdgeConfig = EdgeConfig()
) -> np.ndarray:
    """Canny edges of a BGR (or grey) uint8 image, on the check's grid of ``frame_grid``
    ``(width, height)``: bool (H // d, W // d)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise EdgeConfigError(f"an image is uint8 (H, W[, 3]), got {img.dtype} {img.shape}")
    fw, fh = int(frame_grid[0]), int(frame_grid[1])
    if img.shape != (fh, fw):
        img = cv2.resize(img, (fw, fh), interpolation=cv2.INTER_AREA)
    if config.blur_px > 1:
        img = cv2.GaussianBlur(img, (config.blur_px, config.blur_px), 0)
    edges = cv2.Canny(img, config.canny_low, config.canny_high) > 0
    return _shrink(edges, config.grid(fw, fh))


def distance_map(edges: np.ndarray, config: EdgeConfig = EdgeConfig()) -> np.ndarray:
    """float32 (h, w): distance (grid pixels) of every cell to the nearest edge of ``edges``,
    capped at ``cap_px`` (all ``cap_px`` without an edge)."""
    e = np.asarray(edges, dtype=bool)
    if not e.any():
        return np.full(e.shape, config.cap_px, np.float32)
    dt = cv2.distanceTransform((~e).astype(np.uint8), cv2.DIST_L2, 3)
    return np.minimum(dt, np.float32(config.cap_px)).astype(np.float32, copy=False)


def _shifted_maps(dist: np.ndarray, config: EdgeConfig) -> np.ndarray:
    """float32 (S, h*w): ``dist`` read at every cell + each (dx, dy) shift (cap outside)."""
    m = config.margin
    h, w = dist.shape
    pad = np.pad(dist, m, constant_values=np.float32(config.cap_px))
    maps = [
        pad[m + dy : m + dy + h, m + dx : m + dx + w]
        for dx in config.shifts_x
        for dy in config.shifts_y
    ]
    return np.stack(maps).reshape(len(maps), h * w)


def edge_costs(
    query_edges: np.ndarray | Sequence[np.ndarray],
    candidate_edges: np.ndarray,
    config: EdgeConfig = EdgeConfig(),
) -> np.ndarray:
    """The edge cost of each candidate for one query: float32 (K,), grid pixels in
    [0, ``cap_px``]; lower = the candidate's edges lie on the query's events.

    Args:
        query_edges: bool (h, w) event edges of the query (:func:`frame_edges`), or several
            (one per window of a temporal-window ensemble): their costs are averaged.
        candidate_edges: bool (K, h, w) edges of the candidates (:func:`image_edges`).

    A candidate without an edge pixel costs ``cap_px`` (nothing to check is no evidence).
    """
    cand = np.asarray(candidate_edges, dtype=bool)
    qs = [np.asarray(query_edges, dtype=bool)]
    if qs[0].ndim == 3:
        qs = list(qs[0])
    if cand.ndim != 3 or any(q.shape != cand.shape[1:] for q in qs):
        raise EdgeConfigError(
            f"edge maps disagree: query {[q.shape for q in qs]}, candidates {cand.shape}"
        )
    k = cand.shape[0]
    if k == 0:
        return np.zeros(0, np.float32)
    flat = cand.reshape(k, -1).astype(np.float32)
    count = flat.sum(axis=1)
    out = np.zeros(k, np.float64)
    for q in qs:
        maps = _shifted_maps(distance_map(q, config), config)  # (S, h*w)
        # one matrix-vector product a candidate: faster here than the skinny (K, S) product,
        # which BLAS also spreads over threads the inference threads are still spinning on
        sums = np.stack([maps @ e for e in flat])  # (K, S)
        mean = sums / np.maximum(count, 1.0)[:, None]
        out += np.where(count > 0, mean.min(axis=1), config.cap_px)
    return (out / len(qs)).astype(np.float32)


def pack_edges(edges: np.ndarray) -> np.ndarray:
    """bool (N, h, w) -> uint8 (N, h, ceil(w / 8)), 8 cells a byte (for the index)."""
    return np.packbits(np.asarray(edges, dtype=bool), axis=-1)


def unpack_edges(packed: np.ndarray, width: int) -> np.ndarray:
    """The inverse of :func:`pack_edges`: bool (N, h, ``width``)."""
    return np.unpackbits(np.asarray(packed, dtype=np.uint8), axis=-1, count=int(width)).astype(bool)


def shortlist_edge_costs(
    query_edges: np.ndarray,
    database_edges: np.ndarray,
    ranked: np.ndarray,
    config: EdgeConfig = EdgeConfig(),
) -> np.ndarray:
    """float32 (Q, L) edge costs of every query's shortlist: ``query_edges`` bool (Q, h, w),
    ``database_edges`` bool (M, h, w), ``ranked`` int (Q, L) rows of the database."""
    q = np.asarray(query_edges, dtype=bool)
    db = np.asarray(database_edges, dtype=bool)
    rk = np.asarray(ranked)
    out = np.zeros(rk.shape, np.float32)
    for i in range(len(rk)):
        out[i] = edge_costs(q[i], db[rk[i]], config)
    return out
