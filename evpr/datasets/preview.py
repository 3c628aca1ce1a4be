"""``evpr dataset preview DIR --out preview.png``: look at a dataset.

For a few places (evenly spread along the reference traverse), one column per traverse and,
per place, three rows: the consumer-camera RGB image, the DAVIS APS frame, and the event frame
of the 25 ms before the sample (:func:`evpr.events.frame.event_frame`, the paper's distance
surface). A good dataset shows RGB that changes with the scenario while the event frames of a
place stay alike. Each traverse shows its sample nearest to the place (if within 35 m).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from evpr.core.atomic import atomic_path
from evpr.core.errors import DatasetError, EmptyWindowError, is_int_at_least
from evpr.core.geo import MATCH_RADIUS_M, latlon_of, pairwise_m
from evpr.datasets.format import DEFAULT_WINDOW_US, Dataset, Sample
from evpr.events.frame import FrameConfig, event_frame

log = logging.getLogger(__name__)

KINDS = ("rgb", "aps", "events")
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _blank(tile: tuple[int, int], text: str) -> np.ndarray:
    img = np.full((tile[1], tile[0], 3), 64, np.uint8)
    cv2.putText(img, text, (8, tile[1] // 2), _FONT, 0.5, (200, 200, 200), 1, cv2.LINE_AA)
    return img


def _fit(img: np.ndarray | None, tile: tuple[int, int], missing: str) -> np.ndarray:
    if img is None:
        return _blank(tile, missing)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return cv2.resize(img, tile, interpolation=cv2.INTER_AREA)


def _tile(
    ds: Dataset, s: Sample | None, kind: str, tile: tuple[int, int], window_us: int
) -> np.ndarray:
    if s is None:
        return _blank(tile, f"no sample within {MATCH_RADIUS_M:g} m")
    if kind == "events":
        w, h = ds.sensor
        ev = ds.events(s.traverse).event_window(s.t_us, window_us).events
        try:
            frame = event_frame(ev, w, h, FrameConfig(window_us=window_us), t_end_us=s.t_us)
        except EmptyWindowError:
            return _blank(tile, "no events")
        return _fit(frame, tile, "")
    path = getattr(s, kind)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path is not None else None
    return _fit(img, tile, f"no {kind}" if path is None else "missing image")


def _label(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5) -> None:
    cv2.putText(img, text, org, _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


def render(
    dataset: Dataset,
    places: int = 4,
    traverses: list[str] | None = None,
    split: str | None = None,
    tile_width: int = 240,
) -> np.ndarray:
    """The preview as a BGR uint8 image (H, W, 3); see the module docstring for the layout."""
    ds = dataset
    traverses = traverses or ds.traverses
    for t in traverses:
        ds.samples(t)  # raises DatasetError naming an unknown traverse
    ref = "daytime" if "daytime" in traverses else traverses[0]
    ref_samples = ds.samples(ref, split)
    if not ref_samples:
        raise DatasetError(
            f"{ds.root}: traverse {ref!r} has no samples{f' in split {split!r}' if split else ''}"
        )
    picks = np.unique(
        np.linspace(0, len(ref_samples) - 1, max(1, places) + 2)[1:-1].round().astype(int)
    )
    anchors = [ref_samples[i] for i in picks]
    w, h = ds.sensor
    tile = (tile_width, max(1, round(tile_width * h / w)))
    window_us = int(ds.meta.get("window_us") or DEFAULT_WINDOW_US)
    left, top = 110, 28
    out = np.zeros((top + len(anchors) * 3 * tile[1], left + len(traverses) * tile[0], 3), np.uint8)
    for c, trav in enumerate(traverses):
        _label(out, trav, (left + c * tile[0] + 6, 19), 0.6)
        samples = ds.samples(trav)
        pos = latlon_of(samples)
        for r, anchor in enumerate(anchors):
            chosen = None
            if len(pos):
                d = pairwise_m(np.array([[anchor.lat, anchor.lon]]), pos)[0]
                j = int(d.argmin())
                chosen = samples[j] if d[j] <= MATCH_RADIUS_M else None
            for k, kind in enumerate(KINDS):
                y = top + (r * 3 + k) * tile[1]
                out[y : y + tile[1], left + c * tile[0] : left + (c + 1) * tile[0]] = _tile(
                    ds, chosen, kind, tile, window_us
                )
    for r, anchor in enumerate(anchors):
        for k, kind in enumerate(KINDS):
            y = top + (r * 3 + k) * tile[1]
            _label(out, f"place {r + 1}" if k == 0 else "", (6, y + 20))
            _label(out, kind, (6, y + tile[1] // 2 + 6))
            if k == 0:
                _label(out, f"{anchor.lat:.5f}", (6, y + tile[1] - 24), 0.4)
                _label(out, f"{anchor.lon:.5f}", (6, y + tile[1] - 8), 0.4)
        cv2.line(
            out, (0, top + r * 3 * tile[1]), (out.shape[1], top + r * 3 * tile[1]), (0, 160, 255), 1
        )
    return out


def main(
    dataset: str | os.PathLike,
    out: str | os.PathLike = "preview.png",
    places: int = 4,
    traverses: list[str] | None = None,
    split: str | None = None,
) -> Path:
    """Render the preview of ``dataset`` and write it (atomically) to ``out``; returns ``out``."""
    if not is_int_at_least(places, 1):
        raise DatasetError(f"--places must be at least 1, got {places!r}")
    img = render(Dataset.open(dataset), places, traverses, split)
    out = Path(out)
    with atomic_path(out, suffix=out.suffix or ".png", parents=True) as tmp:  # imwrite reads it
        if not cv2.imwrite(str(tmp), img):
            raise DatasetError(f"{out}: could not write the preview (unknown image extension?)")
    log.info("wrote %s (%dx%d)", out, img.shape[1], img.shape[0])
    return out
