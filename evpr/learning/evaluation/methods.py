"""The evaluated methods: embedding a split with a checkpoint, retrieval, and hybrid re-ranking.

- Cross-modal retrieval only (the paper's "Ours (retrieval)", Table III): event queries
  through the event branch's NetVLAD head, FAISS exact L2 top-k over the RGB database
  descriptors of the image branch.
- Cross-modal hybrid (the paper's "Ours", Tables II and III; Sec. III-D "Inference"): the
  top-K retrieved candidates re-ranked by the classifier score ``model.reranker`` (compact
  bilinear pooling + MLP), best score first; ranks beyond K keep the retrieval order.
- Table II baselines (Sec. IV-C): a single-modality checkpoint trained with the same code
  (RGB camera -> RGB camera, DAVIS APS -> APS, events -> events), retrieval only, as the
  paper uses "these two branches ... independently" as its references.

Which branch embeds which side: the query side goes through ``model.event_branch`` (the
paper's E_event, the query encoder) and the database side through ``model.image_branch``
(E_img); a single-modality checkpoint names its modalities in its config
(``query_modality`` / ``database_modality``) or in ``checkpoint["modality"]``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from evpr.core.errors import DatasetError, EmptyWindowError, ModelError
from evpr.core.geo import latlon_of
from evpr.core.preprocess import frame_grid, preprocess_event_frames, preprocess_images
from evpr.core.scoring import candidate_sq_distances, reorder_top
from evpr.datasets.format import Dataset, Sample

log = logging.getLogger(__name__)

#: Modality names as the model config spells them, and their aliases.
MODALITIES = ("event", "rgb", "aps")
_ALIASES = {"events": "event", "event": "event", "rgb": "rgb", "aps": "aps", "davis": "aps"}


def canonical_modality(name: str) -> str:
    """``"events"`` -> ``"event"`` etc.; raises :class:`ModelError` on an unknown modality."""
    m = _ALIASES.get(str(name).lower())
    if m is None:
        raise ModelError(f"unknown modality {name!r} (expected one of {', '.join(MODALITIES)})")
    return m


def checkpoint_modalities(ckpt: dict[str, Any]) -> tuple[str, str]:
    """(query, database) modality of a loaded checkpoint dict (default: event -> rgb)."""
    cfg = ckpt.get("config") or {}
    mod = ckpt.get("modality") or {}
    q = cfg.get("query_modality") or mod.get("query") or "event"
    d = cfg.get("database_modality") or mod.get("database") or "rgb"
    return canonical_modality(q), canonical_modality(d)


@dataclass
class Embeddings:
    """Descriptors of a list of samples.

    Attributes:
        retr: float32 (N, Dr) L2-normalised retrieval descriptors.
        cls: float32 (N, F) classification features (reranker input).
        latlon: float64 (N, 2) positions in degrees.
    """

    retr: np.ndarray
    cls: np.ndarray
    latlon: np.ndarray


class InputLoader:
    """Raw inputs of samples for one modality, preprocessed with a checkpoint's spec.

    Event frames (the costly part: HDF5 read + distance transform) are cached in memory by
    (traverse, index, frame parameters), so that several checkpoints share them.

    Args:
        dataset: the opened dataset.
    """

    def __init__(self, dataset: Dataset):
        self.dataset = dataset
        self._frames: dict[tuple[str, int, str], np.ndarray] = {}
        self._archives: dict[str, Any] = {}
        self.n_empty = 0

    def _event_frame(self, s: Sample, espec: dict[str, Any]) -> np.ndarray:
        from evpr.events.frame import FrameConfig, event_frame

        fields = espec.get("frame") or {}
        key = (s.traverse, s.index, json.dumps(fields, sort_keys=True, default=str))
        if key in self._frames:
            return self._frames[key]
        cfg = FrameConfig.from_dict(fields) if fields else FrameConfig()
        arch = self._archives.get(s.traverse)
        if arch is None:
            arch = self._archives[s.traverse] = self.dataset.events(s.traverse)
        sw, sh = self.dataset.sensor
        fw = int(espec.get("frame_width") or sw)
        fh = int(espec.get("frame_height") or sh)
        ev = arch.event_window(s.t_us, cfg.window_us).events
        if (sw, sh) != (fw, fh):
            from evpr.events.geometry import map_to_grid

            ev = map_to_grid(ev, sw, sh, fw, fh)
        try:
            frame = event_frame(ev, fw, fh, cfg, t_end_us=s.t_us)
        except EmptyWindowError:
            # no events (or none survive denoising): an edgeless frame, a query that still
            # counts (and most likely fails), as a deployed system would have to answer it
            self.n_empty += 1
            log.warning("%s #%d: empty event window; using a blank frame", s.traverse, s.index)
            frame = np.full((fh, fw), 255, np.uint8)
        self._frames[key] = frame
        return frame

    def _image(self, s: Sample, modality: str) -> np.ndarray:
        path = s.rgb if modality == "rgb" else s.aps
        if path is None:
            raise DatasetError(f"{s.traverse} sample #{s.index}: no {modality} image")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{path}: missing or unreadable {modality} image")
        return img

    def batch(self, samples: Sequence[Sample], modality: str, spec: dict[str, Any]) -> np.ndarray:
        """float32 (B, C, H, W) network input of ``samples`` in ``modality``."""
        if modality == "event":
            frames = [self._event_frame(s, spec["event"]) for s in samples]
            return preprocess_event_frames(frames, spec["event"])
        return preprocess_images([self._image(s, modality) for s in samples], spec["image"])


def embed_samples(
    model: Any,
    side: str,
    samples: Sequence[Sample],
    modality: str,
    spec: dict[str, Any],
    loader: InputLoader,
    device: Any,
    batch_size: int = 32,
    desc: str = "embed",
) -> Embeddings:
    """Run one branch of ``model`` over ``samples``.

    Args:
        model: a loaded ``CrossModalNet`` in eval mode.
        side: ``"query"`` (``model.event_branch``) or ``"database"`` (``model.image_branch``).
        samples: the samples to embed.
        modality: ``event``, ``rgb`` or ``aps`` (what the branch was trained on).
        spec: the checkpoint's preprocessing spec.

    Returns:
        :class:`Embeddings` (retr (N, Dr), cls (N, F), latlon (N, 2)).
    """
    import torch
    from tqdm import tqdm

    branch = model.event_branch if side == "query" else model.image_branch
    retr, cls = [], []
    with torch.inference_mode():
        for i in tqdm(range(0, len(samples), batch_size), desc=desc, leave=False, unit="batch"):
            x = loader.batch(samples[i : i + batch_size], modality, spec)
            r, c = branch(torch.from_numpy(x).to(device))
            retr.append(r.float().cpu().numpy())
            cls.append(c.float().cpu().numpy())
    latlon = latlon_of(samples)
    if not samples:
        return Embeddings(np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32), latlon)
    return Embeddings(
        np.ascontiguousarray(np.concatenate(retr), dtype=np.float32),
        np.ascontiguousarray(np.concatenate(cls), dtype=np.float32),
        latlon,
    )


def retrieve(query_retr: np.ndarray, db_retr: np.ndarray, k: int) -> np.ndarray:
    """Exact L2 top-k (FAISS ``IndexFlatL2``).

    Args:
        query_retr: float32 (Q, D); db_retr: float32 (M, D); k: wanted list length.

    Returns:
        int64 (Q, min(k, M)) database indices, nearest first.
    """
    import faiss

    k = min(int(k), db_retr.shape[0])
    if query_retr.shape[0] == 0 or k == 0:
        return np.zeros((query_retr.shape[0], k), dtype=np.int64)
    index = faiss.IndexFlatL2(db_retr.shape[1])
    index.add(np.ascontiguousarray(db_retr, dtype=np.float32))
    _, ids = index.search(np.ascontiguousarray(query_retr, dtype=np.float32), k)
    return ids.astype(np.int64)


def rerank_scores(
    model: Any, query_cls: np.ndarray, cand_cls: np.ndarray, device: Any, batch_size: int = 16
) -> np.ndarray:
    """Classifier logits ``model.reranker(q (B,F), c (B,K,F)) -> (B,K)`` for all queries.

    Args:
        query_cls: float32 (Q, F); cand_cls: float32 (Q, K, F).

    Returns:
        float32 (Q, K) logits (higher = same place).
    """
    import torch

    out = []
    with torch.inference_mode():
        for i in range(0, query_cls.shape[0], batch_size):
            q = torch.from_numpy(np.ascontiguousarray(query_cls[i : i + batch_size])).to(device)
            c = torch.from_numpy(np.ascontiguousarray(cand_cls[i : i + batch_size])).to(device)
            out.append(model.reranker(q, c).float().cpu().numpy())
    if not out:
        return np.zeros(cand_cls.shape[:2], np.float32)
    return np.concatenate(out)


def squared_distances(
    queries: Embeddings, database: Embeddings, retrieved: np.ndarray
) -> np.ndarray:
    """float32 (Q, L) squared L2 retrieval-descriptor distances of the ``retrieved`` ranking."""
    return candidate_sq_distances(queries.retr, database.retr, retrieved)


def edge_maps(
    loader: InputLoader,
    samples: Sequence[Sample],
    modality: str,
    spec: dict[str, Any],
    cfg: Any = None,
) -> np.ndarray:
    """bool (N, h, w) edge-check maps of ``samples`` (:mod:`evpr.events.edges`, parameters
    ``cfg``, an ``EdgeConfig``; None: the defaults): the event frames' edges, or the images'
    Canny edges on the spec's event frame grid."""
    from evpr.events.edges import EdgeConfig, frame_edges, image_edges

    cfg = cfg or EdgeConfig()
    ev = spec["event"]
    grid = frame_grid(ev)
    if modality == "event":
        maps = [frame_edges(loader._event_frame(s, ev), cfg) for s in samples]
    else:
        maps = [image_edges(loader._image(s, modality), grid, cfg) for s in samples]
    w, h = cfg.grid(*grid)
    return np.stack(maps) if maps else np.zeros((0, h, w), bool)


def hybrid_ranking(
    model: Any,
    queries: Embeddings,
    database: Embeddings,
    retrieved: np.ndarray,
    rerank_k: int,
    device: Any,
    distance_weight: float = 0.0,
    edge_cost: np.ndarray | None = None,
    edge_weight: float = 0.0,
) -> np.ndarray:
    """Re-rank the first ``rerank_k`` retrieved candidates by the classifier score.

    Args:
        retrieved: int64 (Q, L) retrieval ranking (:func:`retrieve`), L >= rerank_k ideally.
        rerank_k: K, the number of candidates re-ranked (clamped to L).
        distance_weight: 0 (the paper's classifier order) or the weight of the fused score
            ``logit - w * squared descriptor distance`` (:mod:`evpr.core.scoring`).
        edge_cost, edge_weight: the edge check's costs float32 (Q, >= K) of ``retrieved``'s
            first candidates and its weight (``logit - w * (distance + edge_weight * e)``).

    Returns:
        int64 (Q, L): the K re-ranked candidates (best first; ties keep the retrieval
        order), then the remaining retrieval ranks unchanged.
    """
    k = min(int(rerank_k), retrieved.shape[1])
    if k <= 1 or retrieved.shape[0] == 0:
        return retrieved.copy()
    scores = rerank_scores(model, queries.cls, database.cls[retrieved[:, :k]], device)
    sq = squared_distances(queries, database, retrieved[:, :k])
    return reorder_top(retrieved, scores, sq, distance_weight, edge_cost, edge_weight)
