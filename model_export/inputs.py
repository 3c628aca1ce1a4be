"""Real network inputs from a dataset (or deterministic synthetic ones) for parity, calibration
and the int8 Recall@1 check.

The paper's protocol (Ji et al., Sec. IV-B): the database is the ``test`` split of ``daytime``;
queries are the ``test`` samples of every traverse. Query event frames are built exactly as the
service builds them: the 25 ms window ending at the sample's time, mapped onto the model's grid,
through :func:`evpr.events.frame.event_frame`, then :mod:`evpr.core.preprocess`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from evpr.core.errors import DatasetError, EmptyWindowError, ModelError
from evpr.core.geo import latlon_of
from evpr.core.preprocess import frame_grid, preprocess_event_frames, preprocess_images

log = logging.getLogger(__name__)

DATABASE_TRAVERSE = "daytime"


@dataclass
class InputSet:
    """Inputs of one modality: raw event frames (eager, uint8) or image paths (read lazily).

    ``latlon`` (N, 2) degrees, or None for synthetic inputs.
    """

    modality: str  # "event", "rgb" or "aps"
    spec: dict[str, Any]  # the full preprocessing spec
    frames: list[np.ndarray] = field(default_factory=list)  # uint8 (h, w), events only
    paths: list[Path] = field(default_factory=list)  # images only
    images: list[np.ndarray] = field(default_factory=list)  # in-memory BGR images (synthetic)
    latlon: np.ndarray | None = None
    traverses: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames) or len(self.paths) or len(self.images)

    def _raw(self, i: int, j: int) -> list[np.ndarray]:
        if self.frames:
            return self.frames[i:j]
        if self.images:
            return self.images[i:j]
        out = []
        for p in self.paths[i:j]:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise DatasetError(f"cannot read image {p}")
            out.append(img)
        return out

    def batches(self, batch_size: int = 16) -> Iterator[np.ndarray]:
        """Preprocessed float32 batches (b, C, H, W) in order."""
        for i in range(0, len(self), batch_size):
            raw = self._raw(i, i + batch_size)
            if self.modality == "event":
                yield preprocess_event_frames(raw, self.spec["event"])
            else:
                yield preprocess_images(raw, self.spec["image"])

    def array(self) -> np.ndarray:
        """All inputs preprocessed, float32 (N, C, H, W)."""
        return np.concatenate(list(self.batches()))


def _spaced(items: list, n: int | None) -> list:
    """At most ``n`` items evenly spaced along ``items`` (all of them when n is None)."""
    if n is None or len(items) <= n:
        return list(items)
    idx = np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))
    return [items[i] for i in idx]


def _frame_setup(spec: dict[str, Any]):
    from evpr.events.frame import FrameConfig

    ev = spec["event"]
    grid = frame_grid(ev)
    known = {f.name for f in fields(FrameConfig)}
    params = {k: v for k, v in (ev.get("frame") or {}).items() if k in known}
    return FrameConfig(**params), grid


def dataset_inputs(
    dataset: Path,
    spec: dict[str, Any],
    modality: str,
    traverses: list[str] | None,
    split: str,
    limit: int | None,
) -> InputSet:
    """Inputs of ``modality`` from the ``split`` samples of ``traverses`` (None: all).

    At most ``limit`` samples, evenly spaced over the concatenated traverses. Event windows that
    hold no events are skipped (logged with a count).

    Raises:
        DatasetError: the dataset or a traverse is missing, or no usable sample is found.
    """
    from evpr.datasets.format import Dataset
    from evpr.events.frame import event_frame
    from evpr.events.geometry import map_to_grid

    ds = Dataset.open(dataset)
    names = ds.traverses if traverses is None else traverses
    samples = [s for t in names for s in ds.samples(t, split)]
    if modality != "event":
        samples = [s for s in samples if getattr(s, modality) is not None]
    samples = _spaced(samples, limit)
    if not samples:
        raise DatasetError(f"{dataset}: no {split} samples with {modality} in {', '.join(names)}")
    out = InputSet(modality=modality, spec=spec)
    kept = []
    if modality == "event":
        cfg, (gw, gh) = _frame_setup(spec)
        w, h = ds.sensor
        archives = {}
        skipped = 0
        for s in samples:
            arch = archives.setdefault(s.traverse, ds.events(s.traverse))
            ev = arch.event_window(s.t_us, cfg.window_us).events
            try:
                out.frames.append(
                    event_frame(map_to_grid(ev, w, h, gw, gh), gw, gh, cfg, t_end_us=s.t_us)
                )
            except EmptyWindowError:
                skipped += 1
                continue
            kept.append(s)
        if skipped:
            log.info("%d of %d %s event windows empty, skipped", skipped, len(samples), split)
        if not kept:
            raise DatasetError(f"{dataset}: every {split} event window is empty")
    else:
        kept = samples
        out.paths = [getattr(s, modality) for s in kept]
    out.latlon = latlon_of(kept)
    out.traverses = [s.traverse for s in kept]
    return out


def query_and_database(
    dataset: Path,
    spec: dict[str, Any],
    modality: dict[str, str],
    n_query: int | None,
    n_database: int | None,
    split: str = "test",
) -> tuple[InputSet, InputSet]:
    """The paper's query set (``split`` of every traverse) and database (``split`` of daytime,
    or of the first traverse if there is no daytime one)."""
    from evpr.datasets.format import Dataset

    names = Dataset.open(dataset).traverses
    db_trav = DATABASE_TRAVERSE if DATABASE_TRAVERSE in names else names[0]
    query = dataset_inputs(dataset, spec, modality["query"], None, split, n_query)
    database = dataset_inputs(dataset, spec, modality["database"], [db_trav], split, n_database)
    return query, database


def synthetic_inputs(spec: dict[str, Any], modality: str, n: int, seed: int = 0) -> InputSet:
    """``n`` deterministic smooth random inputs (low-resolution noise, upscaled) of ``modality``.

    Only for exports without a dataset; the model directory records that parity was synthetic.
    """
    if n < 1:
        raise ModelError("synthetic inputs need n >= 1")
    rng = np.random.default_rng(seed)
    part = spec["event"] if modality == "event" else spec["image"]
    w, h = int(part["width"]), int(part["height"])
    out = InputSet(modality=modality, spec=spec)
    for _ in range(n):
        shape = (max(2, h // 8), max(2, w // 8)) + (() if modality == "event" else (3,))
        low = rng.integers(0, 256, size=shape, dtype=np.uint8)
        img = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
        (out.frames if modality == "event" else out.images).append(img)
    return out
