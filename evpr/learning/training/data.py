"""Training inputs: cached event frames and images, augmentation, triplet bookkeeping.

Every network input goes through :mod:`evpr.core.preprocess` (the spec saved in the checkpoint), so
training and serving preprocess identically. Raw inputs are cached in memory as uint8 at
``cache_scale`` x the network input size (event frames are built once per sample with
:func:`evpr.events.frame.event_frame` on the dataset's sensor grid; optionally kept on disk in
``cache_dir``). Training views are random crops (scale in [min_crop, 1], random position: shifts
and crops) of the cached array, resized by the preprocessing; evaluation views (validation, the
mining cache) are the raw input resized once to the network input, exactly as export, the index
builder and the service preprocess it (no train/serve skew).

Triplets (Ji et al., Sec. III-D): anchor = the query-modality input of a train sample (event
frame), positive = the database-modality image of the same place, negative = a database image of
a place farther than the evaluation radius (35 m). ``positives="database"``: the positive and the
negatives are images of the database traverse (daytime), the positive the GPS-nearest one;
``positives="same"``: the positive is the anchor sample's own image (the paper's pairing) and the
negatives come from the anchor's traverse.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from evpr.core.atomic import atomic_path
from evpr.core.errors import EmptyWindowError, EvprError
from evpr.core.geo import MATCH_RADIUS_M, latlon_of, pairwise_m
from evpr.core.preprocess import preprocess_event_frames, preprocess_images, resize_to_input
from evpr.datasets.format import Dataset, Sample
from evpr.events.edges import EdgeConfig, frame_edges, image_edges, pack_edges, unpack_edges
from evpr.events.frame import FrameConfig, event_frame

log = logging.getLogger(__name__)

POSITIVES = ("database", "same")

#: Event windows are read from the archive in runs of at most this many events.
READ_CHUNK_EVENTS = 4_000_000

Key = tuple[str, int, str]  # (traverse, sample index, modality)


def _key(s: Sample, modality: str) -> Key:
    return (s.traverse, s.index, modality)


class InputStore:
    """Loads, caches and preprocesses the inputs of samples.

    Args:
        dataset: the opened dataset.
        spec: preprocessing spec (``evpr.core.preprocess.default_spec``).
        frame_config: event-frame parameters.
        cache_scale: cached arrays are this many times the network input size (room for crops).
        cache_dir: optional directory for event frames on disk (reused across runs).
    """

    def __init__(
        self,
        dataset: Dataset,
        spec: dict[str, Any],
        frame_config: FrameConfig = FrameConfig(),
        cache_scale: float = 1.25,
        cache_dir: Path | None = None,
    ):
        self.ds = dataset
        self.spec = spec
        self.frame_config = frame_config
        w, h = int(spec["event"]["width"]), int(spec["event"]["height"])
        self.cache_size = (max(1, round(w * cache_scale)), max(1, round(h * cache_scale)))
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._mem: dict[Key, np.ndarray] = {}
        self._view: dict[Key, np.ndarray] = {}
        self._edges: dict[Key, np.ndarray] = {}
        self.edge_config = EdgeConfig()
        self.missing: set[Key] = set()

    def _shrink(self, img: np.ndarray) -> np.ndarray:
        cw, ch = self.cache_size
        if img.shape[1] <= cw and img.shape[0] <= ch:
            return np.ascontiguousarray(img)
        return cv2.resize(img, (cw, ch), interpolation=cv2.INTER_AREA)

    def _put(self, key: Key, raw: np.ndarray) -> None:
        """Cache ``raw`` (the full-resolution input): a crop source and the evaluation view."""
        part = self.spec["event" if key[2] == "event" else "image"]
        self._mem[key] = self._shrink(raw)
        self._view[key] = np.ascontiguousarray(resize_to_input(raw, part))
        # the edge check's maps (evpr.events.edges), from full resolution, packed 8 cells a
        # byte (2.8 KB an input for the DAVIS346, against 22 KB for its evaluation view)
        if key[2] == "event":
            edges = frame_edges(raw, self.edge_config)
        else:
            edges = image_edges(raw, self.ds.sensor, self.edge_config)
        self._edges[key] = pack_edges(edges[None])[0]

    def _frames_file(self, traverse: str) -> Path | None:
        if self.cache_dir is None:
            return None
        tag = json.dumps(
            [str(self.ds.root), traverse, self.frame_config.to_dict(), "full-resolution/2"],
            sort_keys=True,
        )
        h = hashlib.sha1(tag.encode()).hexdigest()[:12]
        return self.cache_dir / f"frames-{self.ds.name}-{traverse}-{h}.npz"

    def _load_frames(self, traverse: str, samples: list[Sample]) -> None:
        todo = [s for s in samples if _key(s, "event") not in self._mem]
        todo = [s for s in todo if _key(s, "event") not in self.missing]
        if not todo:
            return
        path = self._frames_file(traverse)
        if path is not None and path.is_file():
            with np.load(path) as z:
                idx, frames, bad = z["index"], z["frames"], z["bad"]
            for i, f in zip(idx.tolist(), frames, strict=True):
                self._put((traverse, i, "event"), f)
            self.missing.update((traverse, int(i), "event") for i in bad)
            todo = [s for s in todo if _key(s, "event") not in self._mem]
            todo = [s for s in todo if _key(s, "event") not in self.missing]
            if not todo:
                return
        archive = self.ds.events(traverse)
        w, h = self.ds.sensor
        win = int(self.frame_config.window_us)
        todo = sorted(todo, key=lambda s: s.t_us)
        t_end = np.array([s.t_us for s in todo], dtype=np.int64)
        hi = np.asarray(archive.searchsorted(t_end, "right"))
        lo = np.asarray(archive.searchsorted(t_end - win, "right"))
        full: dict[int, np.ndarray] = {}  # full-resolution frames built here (for the disk cache)
        bar = tqdm(total=len(todo), desc=f"event frames {traverse}", leave=False, unit="frame")
        i = 0
        while i < len(todo):  # read runs of consecutive windows in one go (bounded memory)
            j = i + 1
            while j < len(todo) and hi[j] - lo[i] <= READ_CHUNK_EVENTS:
                j += 1
            chunk = archive.read(int(lo[i]), int(hi[j - 1]))
            for k in range(i, j):
                ev = chunk[lo[k] - lo[i] : hi[k] - lo[i]]
                s = todo[k]
                try:
                    f = event_frame(ev, w, h, self.frame_config, t_end_us=s.t_us)
                except EmptyWindowError:
                    self.missing.add(_key(s, "event"))
                    continue
                self._put(_key(s, "event"), f)
                full[s.index] = f
            bar.update(j - i)
            i = j
        bar.close()
        if path is not None:
            if path.is_file():  # keep what an earlier run cached for other samples
                with np.load(path) as z:
                    for i, f in zip(z["index"].tolist(), z["frames"], strict=True):
                        full.setdefault(int(i), f)
            mine = sorted(full)
            bad = sorted(k[1] for k in self.missing if k[0] == traverse and k[2] == "event")
            stacked = np.stack([full[i] for i in mine]) if mine else np.zeros((0, h, w), np.uint8)
            # ending in .npz, the temporary gets no second .npz from savez
            with atomic_path(path, suffix=".npz", parents=True) as tmp:
                np.savez_compressed(
                    tmp, index=np.array(mine, np.int64), frames=stacked, bad=np.array(bad, np.int64)
                )

    def _load_images(self, samples: list[Sample], modality: str) -> None:
        todo = [s for s in samples if _key(s, modality) not in self._mem]
        for s in tqdm(
            todo, desc=f"{modality} images", leave=False, unit="img", disable=len(todo) < 50
        ):
            p = s.rgb if modality == "rgb" else s.aps
            img = cv2.imread(str(p), cv2.IMREAD_COLOR) if p is not None else None
            if img is None:
                self.missing.add(_key(s, modality))
                continue
            self._put(_key(s, modality), img)

    def load(self, samples: list[Sample], modality: str) -> list[Sample]:
        """Cache the ``modality`` inputs of ``samples``; returns those that have one."""
        if modality == "event":
            by_trav: dict[str, list[Sample]] = {}
            for s in samples:
                by_trav.setdefault(s.traverse, []).append(s)
            for t, ss in by_trav.items():
                self._load_frames(t, ss)
        elif modality in ("rgb", "aps"):
            self._load_images(samples, modality)
        else:
            raise EvprError(f"unknown modality {modality!r}")
        ok = [s for s in samples if _key(s, modality) in self._mem]
        if len(ok) < len(samples):
            log.warning(
                "%d of %d samples have no %s input; skipped",
                len(samples) - len(ok),
                len(samples),
                modality,
            )
        return ok

    def edges(self, samples: list[Sample], modality: str) -> np.ndarray:
        """bool (N, h, w) edge-check maps of cached ``samples`` (:mod:`evpr.events.edges`:
        an event frame's edges, or an image's Canny edges on the sensor grid)."""
        w, h = self.edge_config.grid(*self.ds.sensor)
        if not samples:
            return np.zeros((0, h, w), bool)
        try:
            packed = np.stack([self._edges[_key(s, modality)] for s in samples])
        except KeyError as exc:
            raise EvprError(f"no cached {modality} input for {exc.args[0]}") from None
        return unpack_edges(packed, w)

    def raw(self, s: Sample, modality: str) -> np.ndarray:
        return self._mem[_key(s, modality)]

    def batch(
        self,
        samples: list[Sample],
        modality: str,
        rng: np.random.Generator | None = None,
        min_crop: float = 0.8,
    ) -> np.ndarray:
        """Network inputs float32 (B, C, H, W): random crops of the cache when ``rng`` is
        given, else the evaluation views (the serving preprocessing)."""
        if rng is None:
            arrs = [self._view[_key(s, modality)] for s in samples]
        else:
            arrs = [random_crop(self.raw(s, modality), rng, min_crop) for s in samples]
        if modality == "event":
            return preprocess_event_frames(arrs, self.spec["event"])
        return preprocess_images(arrs, self.spec["image"])


def random_crop(img: np.ndarray, rng: np.random.Generator, min_scale: float = 0.8) -> np.ndarray:
    """A random crop of ``img`` keeping its aspect ratio: side scale in [min_scale, 1], random
    position (a shift of up to (1 - scale) of the image)."""
    if min_scale >= 1.0:
        return img
    h, w = img.shape[:2]
    s = rng.uniform(min_scale, 1.0)
    cw, ch = max(8, round(w * s)), max(8, round(h * s))
    x0 = int(rng.integers(0, w - cw + 1))
    y0 = int(rng.integers(0, h - ch + 1))
    return img[y0 : y0 + ch, x0 : x0 + cw]


@dataclass
class TripletSet:
    """Anchors, their positive and their negative pool (database-modality images).

    Attributes:
        anchors: train samples with a query-modality input (every traverse).
        pools: pool name -> database-modality samples (positives and negatives are drawn here).
        anchor_pool: pool name of each anchor.
        positive: index of each anchor's positive in its pool.
        far: per anchor, bool mask over its pool: farther than ``neg_radius_m``.
    """

    anchors: list[Sample]
    pools: dict[str, list[Sample]]
    anchor_pool: list[str]
    positive: np.ndarray
    far: list[np.ndarray] = field(repr=False)

    def __len__(self) -> int:
        return len(self.anchors)


def build_triplets(
    ds: Dataset,
    store: InputStore,
    query_modality: str,
    database_modality: str,
    positives: str = "database",
    database_traverse: str = "daytime",
    split: str = "train",
    pos_radius_m: float = 10.0,
    neg_radius_m: float = MATCH_RADIUS_M,
) -> TripletSet:
    """Build the triplet bookkeeping of ``split`` (inputs are cached in ``store``).

    Anchors whose positive is farther than ``pos_radius_m`` are dropped; with the same modality
    on both sides, an anchor is never its own positive.
    """
    if positives not in POSITIVES:
        raise EvprError(f"positives={positives!r}: expected one of {POSITIVES}")
    same_mod = query_modality == database_modality
    pools: dict[str, list[Sample]] = {}
    if positives == "database":
        pools[database_traverse] = store.load(
            ds.samples(database_traverse, split), database_modality
        )
    anchors, anchor_pool, pos, far = [], [], [], []
    for t in ds.traverses:
        cand = store.load(ds.samples(t, split), query_modality)
        if positives == "same":
            pools[t] = store.load(ds.samples(t, split), database_modality)
        pname = database_traverse if positives == "database" else t
        pool = pools[pname]
        if not cand or not pool:
            continue
        d = pairwise_m(latlon_of(cand), latlon_of(pool))  # (A, P)
        if same_mod:
            for i, s in enumerate(cand):  # never the identical input
                for j, p in enumerate(pool):
                    if p.traverse == s.traverse and p.index == s.index:
                        d[i, j] = np.inf
        if positives == "same" and not same_mod:
            ids = {p.index: j for j, p in enumerate(pool)}
            best = np.array([ids.get(s.index, -1) for s in cand])
            bd = np.where(best >= 0, 0.0, np.inf)
        else:
            best = d.argmin(axis=1)
            bd = d[np.arange(len(cand)), best]
        for i, s in enumerate(cand):
            if bd[i] > pos_radius_m:
                continue
            anchors.append(s)
            anchor_pool.append(pname)
            pos.append(int(best[i]))
            far.append(d[i] > neg_radius_m)
    if not anchors:
        raise EvprError(
            f"{ds.root}: no {split} anchors with a positive within {pos_radius_m} m "
            f"(query {query_modality}, database {database_modality}, positives={positives})"
        )
    n_far = np.array([f.sum() for f in far])
    if (n_far == 0).any():
        raise EvprError(f"{ds.root}: some {split} anchors have no negative beyond {neg_radius_m} m")
    log.info(
        "%s triplets: %d anchors over %d traverses, pools %s, positives=%s",
        split,
        len(anchors),
        len({a.traverse for a in anchors}),
        {k: len(v) for k, v in pools.items()},
        positives,
    )
    return TripletSet(anchors, pools, anchor_pool, np.array(pos, np.int64), far)


@dataclass
class EvalSplit:
    """A retrieval evaluation: database samples and per-traverse query samples."""

    database: list[Sample]
    queries: dict[str, list[Sample]]


def build_eval_split(
    ds: Dataset,
    store: InputStore,
    query_modality: str,
    database_modality: str,
    split: str = "val",
    database_traverse: str = "daytime",
    max_queries: int | None = None,
    seed: int = 0,
) -> EvalSplit:
    """Database = ``split`` of ``database_traverse``; queries = ``split`` of every traverse
    (at most ``max_queries`` per traverse, a fixed random subset)."""
    db = store.load(ds.samples(database_traverse, split), database_modality)
    rng = np.random.default_rng(seed)
    queries = {}
    for t in ds.traverses:
        q = store.load(ds.samples(t, split), query_modality)
        if max_queries is not None and len(q) > max_queries:
            q = [q[i] for i in sorted(rng.choice(len(q), max_queries, replace=False))]
        if q:
            queries[t] = q
    if not db or not queries:
        raise EvprError(f"{ds.root}: the {split} split has no database or no queries")
    return EvalSplit(db, queries)
