"""evpr.core.scoring: the fused score with the edge check, and the val choice over its weights."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.scoring import EDGE_WEIGHTS, choose_fusion, fused_scores, reorder_top, rerank_order

LOGIT = np.array([[2.0, 1.0, 0.0]])
DIST = np.array([[0.30, 0.10, 0.20]])
EDGE = np.array([[3.0, 2.0, 0.5]])  # pixels: the third candidate's edges lie on the events


@pytest.mark.parametrize(
    "w, e, want",
    [
        (0.0, 0.0, [0, 1, 2]),  # the paper's order: by logit
        (0.0, 1.0, [0, 1, 2]),  # no fused weight: the edge weight has nothing to scale
        (10.0, 0.0, [1, 0, 2]),  # 2-3, 1-1, 0-2
        (10.0, 1.0, [2, 1, 0]),  # 2-33, 1-21, 0-7
    ],
)
def test_the_edge_cost_joins_the_distance(w, e, want):
    assert rerank_order(LOGIT, DIST, w, EDGE, e)[0].tolist() == want
    expect = LOGIT - w * (DIST + e * EDGE) if w else LOGIT
    np.testing.assert_allclose(fused_scores(LOGIT, DIST, w, EDGE, e), expect)


def test_without_edge_costs_the_fused_score_is_unchanged():
    np.testing.assert_allclose(fused_scores(LOGIT, DIST, 10.0, None, 1.0), LOGIT - 10.0 * DIST)


def test_reorder_top_keeps_the_tail_and_uses_the_first_k_edge_costs():
    ranked = np.array([[7, 8, 9, 4, 5]])
    out = reorder_top(ranked, LOGIT, np.c_[DIST, [[9, 9]]], 10.0, np.c_[EDGE, [[0, 0]]], 1.0)
    assert out.tolist() == [[9, 8, 7, 4, 5]]


def test_choose_fusion_offers_edge_weights_only_with_a_fused_weight():
    seen = []

    def r1(k, w, e):
        seen.append((k, w, e))
        return 0.5 + 0.1 * (w == 32.0) + 0.2 * (e == 0.64) - 0.01 * (k == 10)

    c = choose_fusion(r1, [5, 10], (0.0, 32.0, 64.0), baseline=0.5, edge_weights=EDGE_WEIGHTS)
    assert (c["depth"], c["distance_weight"], c["edge_weight"]) == (5, 32.0, 0.64)
    assert c["gain"] == pytest.approx(0.3)
    assert not [s for s in seen if s[1] == 0.0 and s[2] > 0]  # w = 0 never gets an edge weight
    assert set(c["table"]) == {"0.0", "32.0", "64.0"}  # edge weight 0, every weight
    assert set(c["edge_table"]) == {str(e) for e in EDGE_WEIGHTS if e}
    assert set(c["edge_table"]["0.64"]) == {"32.0", "64.0"}


def test_choose_fusion_ties_prefer_no_edge_check_then_the_smaller_weight():
    c = choose_fusion(lambda k, w, e: 0.7, [5, 10], (0.0, 8.0), edge_weights=(0.0, 0.5))
    assert (c["depth"], c["distance_weight"], c["edge_weight"]) == (5, 0.0, 0.0)
    c = choose_fusion(
        lambda k, w, e: 0.7 + 0.1 * (e > 0), [5], (0.0, 8.0, 16.0), edge_weights=(0.5, 1.0)
    )
    assert (c["distance_weight"], c["edge_weight"]) == (8.0, 0.5)
    assert "edge_table" not in choose_fusion(lambda k, w, e: 0.1, [5], (0.0, 8.0))


def test_rerank_policy_round_trips_and_is_the_confidence_policy():
    from evpr.confidence.ranked import Policy
    from evpr.core.scoring import RerankPolicy

    p = RerankPolicy(10, 32.0, 1.28)
    assert RerankPolicy.from_dict(p.to_dict()) == p
    assert RerankPolicy.from_dict({"depth": 5}) == RerankPolicy(5, 0.0, 0.0)
    assert Policy is RerankPolicy


def test_fused_costs_are_the_fused_score_in_distance_units():
    from evpr.core.scoring import fused_costs, fused_scores

    rng = np.random.default_rng(0)
    logits, d, e = rng.normal(size=(3, 4, 7))
    for w, lam in ((2.0, 0.0), (32.0, 1.28)):
        got = fused_costs(logits, d, w, e, lam)
        assert np.allclose(got, -fused_scores(logits, d, w, e, lam) / w)
        # the same order, reversed: lower cost = higher score
        assert (
            np.argsort(got, axis=1) == np.argsort(-fused_scores(logits, d, w, e, lam), axis=1)
        ).all()
    with pytest.raises(ValueError, match="distance weight"):
        fused_costs(logits, d, 0.0)
