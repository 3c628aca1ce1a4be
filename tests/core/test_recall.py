"""Recall@N within 35 m (numpy), ranking and re-ranking."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.recall import rank_by_distance, recall_at_n, rerank, retrieval_recall

M_PER_DEG = 111_195.0  # metres per degree of latitude (mean Earth radius)


def _lat(metres):
    return np.stack([np.asarray(metres, float) / M_PER_DEG, np.zeros(len(metres))], axis=1)


def test_recall_by_hand():
    db = _lat([0, 100, 200, 300])
    q = _lat([10, 190, 1000])  # the third query has no database sample within 35 m
    ranked = np.array([[1, 0, 2], [2, 3, 1], [0, 1, 2]])
    r = recall_at_n(ranked, q, db, ns=(1, 2, 3))
    assert r["n_queries"] == 2 and r["n_unanswerable"] == 1
    assert r["recall"] == {1: 0.5, 2: 1.0, 3: 1.0}
    assert r["chance"] == pytest.approx(0.25)
    # 35 m is inclusive, 36 m is not
    assert recall_at_n(np.array([[0]]), _lat([34.9]), db, ns=(1,))["recall"][1] == 1.0
    assert recall_at_n(np.array([[1]]), _lat([36]), _lat([0, 500]), ns=(1,))["n_queries"] == 0


def test_short_lists_and_padding():
    db = _lat([0, 100])
    r = recall_at_n(np.array([[1, -1]]), _lat([0]), db, ns=(1, 5))
    assert r["recall"] == {1: 0.0, 5: 0.0}


def test_rank_by_distance_matches_bruteforce():
    rng = np.random.default_rng(0)
    q, d = rng.standard_normal((5, 8)), rng.standard_normal((20, 8))
    ranked = rank_by_distance(q, d, 7)
    brute = np.argsort(((q[:, None] - d[None]) ** 2).sum(-1), axis=1)[:, :7]
    np.testing.assert_array_equal(ranked, brute)
    assert rank_by_distance(q, d, 50).shape == (5, 20)


def test_retrieval_recall_perfect_descriptors():
    pos = np.arange(0, 1000, 10.0)
    desc = np.stack([pos, np.zeros_like(pos)], 1)
    r = retrieval_recall(desc + 1.0, desc, _lat(pos + 1), _lat(pos))
    assert r["recall"][1] == 1.0


def test_rerank():
    ranked = np.array([[5, 6, 7, 8]])
    out = rerank(ranked, np.array([[0.1, 0.9, 0.5]]))
    np.testing.assert_array_equal(out, [[6, 7, 5, 8]])
