"""Embedding a split with a checkpoint, and the edge check's costs of its shortlists.

One :class:`Runner` per evaluation: it shares the event-frame cache (:class:`InputLoader`)
across the checkpoints, the databases (the paper's stretch and the whole route) and the
window lengths of an ensemble.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np

from evpr.datasets.format import Dataset, Sample
from evpr.events.edges import EdgeConfig, shortlist_edge_costs
from evpr.learning.evaluation import methods
from evpr.learning.evaluation.splits import Split


def window_spec(ckpt: dict, window_ms: float) -> dict:
    """The checkpoint's preprocessing spec with its event window set to ``window_ms``."""
    spec = copy.deepcopy(ckpt["preprocess"])
    frame = dict(spec["event"].get("frame") or {})
    frame["window_us"] = int(round(float(window_ms) * 1000))
    spec["event"]["frame"] = frame
    return spec


def edge_config(ckpt: dict) -> EdgeConfig:
    """The edge check's parameters the checkpoint's re-ranker stage chose with (its metrics'
    ``edge_check``), else the defaults."""
    d = (ckpt.get("metrics") or {}).get("edge_check")
    return EdgeConfig.from_dict(d) if isinstance(d, dict) else EdgeConfig()


class Runner:
    """Embeds splits with checkpoints, sharing the event-frame cache."""

    def __init__(self, ds: Dataset, device: Any, batch_size: int):
        self.ds = ds
        self.device = device
        self.batch_size = batch_size
        self.loader = methods.InputLoader(ds)
        self._edges: dict[tuple, np.ndarray] = {}

    def _embed(self, model, role: str, samples: list[Sample], modality: str, spec, desc: str):
        return methods.embed_samples(
            model, role, samples, modality, spec, loader=self.loader, device=self.device,
            batch_size=self.batch_size, desc=desc,
        )  # fmt: skip

    def embed_database(self, model, ckpt: dict, sp: Split, tag: str) -> methods.Embeddings:
        """The database's embeddings (:class:`~evpr.learning.evaluation.methods.Embeddings`)."""
        _, d_mod = methods.checkpoint_modalities(ckpt)
        return self._embed(model, "database", sp.db, d_mod, ckpt["preprocess"], f"{tag} db")

    def embed_queries(self, model, ckpt: dict, sp: Split, tag: str) -> dict:
        """Per traverse: its queries' embeddings."""
        q_mod, _ = methods.checkpoint_modalities(ckpt)
        spec = ckpt["preprocess"]
        return {
            t: self._embed(model, "query", q, q_mod, spec, f"{tag} {t}")
            for t, q in sp.queries.items()
        }

    def embed(self, model, ckpt: dict, sp: Split, tag: str):
        """``(database, {traverse: queries})`` embeddings of ``sp``."""
        return self.embed_database(model, ckpt, sp, tag), self.embed_queries(model, ckpt, sp, tag)

    def embed_windows(self, model, ckpt: dict, sp: Split, windows_ms) -> dict[str, list]:
        """Per traverse: the query embeddings of each window length (ms)."""
        q_mod, _ = methods.checkpoint_modalities(ckpt)
        out: dict[str, list] = {t: [] for t in sp.queries}
        for w in windows_ms:
            spec = window_spec(ckpt, w)
            for t, q in sp.queries.items():
                out[t].append(self._embed(model, "query", q, q_mod, spec, f"{w:g} ms {t}"))
        return out

    def edge_costs(
        self, ckpt: dict, sp: Split, ranked: dict[str, np.ndarray], windows_ms=None
    ) -> dict[str, np.ndarray]:
        """Per traverse: float32 (Q, L) edge costs (pixels) of the ``ranked`` candidates; with
        ``windows_ms``, averaged over the windows' frames of an ensemble (as the service
        averages them), else of the model's one window."""
        cfg = edge_config(ckpt)
        q_mod, d_mod = methods.checkpoint_modalities(ckpt)
        specs = [window_spec(ckpt, w) for w in windows_ms] if windows_ms else [ckpt["preprocess"]]
        db = self.edge_maps(sp.db, d_mod, specs[0], cfg)
        out = {}
        for t, r in ranked.items():
            costs = [
                shortlist_edge_costs(self.edge_maps(sp.queries[t], q_mod, spec, cfg), db, r, cfg)
                for spec in specs
            ]
            out[t] = np.mean(costs, axis=0).astype(np.float32)
        return out

    def edge_maps(
        self, samples: list[Sample], modality: str, spec: dict, cfg: EdgeConfig
    ) -> np.ndarray:
        """:func:`evpr.learning.evaluation.methods.edge_maps`, computed once per samples, modality,
        event spec and parameters (the evaluation asks again for the val choice, the rows of
        both databases, the sequence rows and the confidence block)."""
        key = (
            modality,
            tuple((s.traverse, s.index) for s in samples),
            json.dumps(spec["event"], sort_keys=True),
            cfg,
        )
        if key not in self._edges:
            self._edges[key] = methods.edge_maps(self.loader, samples, modality, spec, cfg)
        return self._edges[key]
