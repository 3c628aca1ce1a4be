"""Retrieval and hybrid re-ranking on hand-made descriptors with a stand-in re-ranker."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evpr.core.errors import ModelError
from evpr.learning.evaluation import methods as M


class DotReranker(torch.nn.Module):
    """Scores a candidate by the dot product of classification features."""

    def forward(self, q, c):  # (B,F), (B,K,F) -> (B,K)
        return torch.einsum("bf,bkf->bk", q, c)


class FakeModel:
    reranker = DotReranker()


def _emb(retr, cls):
    retr = np.asarray(retr, np.float32)
    return M.Embeddings(retr, np.asarray(cls, np.float32), np.zeros((len(retr), 2)))


def test_retrieve_exact_nearest_first():
    db = np.eye(4, dtype=np.float32)
    q = np.array([[0.1, 0.9, 0.0, 0.2], [1.0, 0.0, 0.0, 0.5]], np.float32)
    ids = M.retrieve(q, db, k=10)  # clamped to the database size
    assert ids.shape == (2, 4)
    assert ids[0, :2].tolist() == [1, 3] and ids[1, :2].tolist() == [0, 3]


def test_hybrid_reranks_only_top_k():
    # database cls features: candidate i scores i with query cls [1]
    db = _emb(np.zeros((5, 2)), [[0.0], [1.0], [2.0], [3.0], [4.0]])
    q = _emb(np.zeros((1, 2)), [[1.0]])
    retrieved = np.array([[0, 1, 2, 3, 4]])
    out = M.hybrid_ranking(FakeModel(), q, db, retrieved, rerank_k=3, device="cpu")
    assert out.tolist() == [[2, 1, 0, 3, 4]]  # first 3 by score, the rest in retrieval order
    out = M.hybrid_ranking(FakeModel(), q, db, retrieved, rerank_k=50, device="cpu")
    assert out.tolist() == [[4, 3, 2, 1, 0]]
    assert M.hybrid_ranking(FakeModel(), q, db, retrieved, 1, "cpu").tolist() == retrieved.tolist()


def test_hybrid_ties_keep_retrieval_order():
    db = _emb(np.zeros((3, 1)), [[1.0], [1.0], [1.0]])
    q = _emb(np.zeros((2, 1)), [[1.0], [1.0]])
    retrieved = np.array([[2, 0, 1], [1, 2, 0]])
    out = M.hybrid_ranking(FakeModel(), q, db, retrieved, 3, "cpu")
    assert out.tolist() == retrieved.tolist()


def test_checkpoint_modalities():
    assert M.checkpoint_modalities({"modality": {"query": "event", "database": "rgb"}}) == (
        "event",
        "rgb",
    )
    cfg = {"config": {"query_modality": "events", "database_modality": "events"}}
    assert M.checkpoint_modalities(cfg) == ("event", "event")
    assert M.checkpoint_modalities({}) == ("event", "rgb")
    with pytest.raises(ModelError, match="thermal"):
        M.checkpoint_modalities({"config": {"query_modality": "thermal"}})
