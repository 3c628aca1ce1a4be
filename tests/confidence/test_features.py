"""The calibrator's inputs on synthetic shortlists: the distance-ratio test, the support, the
fused and edge margins, and the sequence belief."""

import numpy as np
import pytest

from evpr.confidence.features import (
    BURST_RERANK,
    BURST_RETRIEVAL,
    GAP_CAP,
    RECENT_N,
    SEQUENCE,
    answer_estimate,
    burst_features,
    competitor,
    history_cost,
    recent_belief,
    sequence_features,
    served_order,
)
from evpr.sequence import Observation, SequenceParams, rank_last

STEP = 10.0 / 111_195.0  # 10 m of latitude, in degrees


def _route(places):
    """(S, 2) positions at these places (multiples of 10 m along a street)."""
    return np.stack([-27.47 + np.asarray(places) * STEP, np.full(len(places), 153.02)], 1)


def test_distance_ratio_test_compares_with_the_first_far_candidate():
    ll = _route([0, 1, 2, 30, 31])  # three within 20 m, two 300 m away
    sq = np.array([0.5, 0.6, 0.7, 0.9, 1.0])
    x = burst_features(ll, sq)
    assert x.shape == (len(BURST_RETRIEVAL),)
    assert x[0] == pytest.approx(0.5)  # the answer's distance
    assert x[1] == pytest.approx(0.4)  # the first far candidate (0.9) minus it
    assert x[2] == pytest.approx(3 / 5)  # 3 of the first 5 within 35 m of the answer


def test_no_far_candidate_is_the_strongest_gap():
    x = burst_features(_route([0, 1, 2]), np.array([0.5, 0.6, 0.7]))
    assert x[1] == GAP_CAP and x[2] == 1.0


@pytest.mark.parametrize("weight", [0.0, 32.0])
def test_reranked_features_follow_the_served_answer(weight):
    ll = _route([0, 30, 1, 31, 2, 60])
    sq = np.array([0.50, 0.52, 0.6, 0.7, 0.8, 0.9])
    logits = np.array([0.0, 3.0, 0.0, -1.0, 0.0, np.nan])  # candidate 1 (300 m) wins
    order = served_order(sq, logits, 5, weight, None, 0.0)
    assert order[0] == 1 and list(order[5:]) == [5]
    x = burst_features(ll, sq, logits, depth=5, distance_weight=weight)
    assert x.shape == (len(BURST_RERANK),)
    assert x[0] == pytest.approx(0.52) and x[4] == pytest.approx(3.0)
    scale = weight or 1.0
    fused = logits[:5] - weight * sq[:5]
    # the best far candidate of the answer (candidates 0, 2, 4 are 300 m from it)
    far = [0, 2, 4]
    best = far[int(np.argmax(fused[far]))]
    assert x[3] == pytest.approx((fused[1] - fused[best]) / scale)
    assert x[5] == 0.0  # no edge check


def test_the_competitor_beyond_the_reranked_depth():
    ll = _route([0, 1, 2, 40])
    assert competitor(ll, 0, 3, 35.0) == 3  # none of the first 3 is far: score the 4th
    assert competitor(ll, 0, 4, 35.0) is None  # it is among the re-ranked already
    assert competitor(_route([0, 1]), 0, 1, 35.0) is None  # no far candidate at all
    sq = np.array([0.5, 0.6, 0.7, 0.9])
    logits = np.array([1.0, 0.0, 0.0, -2.0])
    edge = np.array([1.0, 2.0, 2.0, 4.0])
    x = burst_features(ll, sq, logits, depth=3, distance_weight=10.0, edge=edge, edge_weight=0.5)
    # the answer (0) against the competitor (3): fused gap in distance units, edge gap in px
    f0, f3 = 1.0 - 10 * (0.5 + 0.5 * 1.0), -2.0 - 10 * (0.9 + 0.5 * 4.0)
    assert x[3] == pytest.approx((f0 - f3) / 10.0)
    assert x[1] == pytest.approx(0.4) and x[5] == pytest.approx(3.0)


def test_answer_estimate_pools_near_the_first():
    ll = _route([0, 1, 30])
    est = answer_estimate(ll, np.array([0.5, 0.5, 0.6]), None, np.arange(3), top_k=3)
    assert est["support"] == 2
    assert est["lat"] == pytest.approx(-27.47 + 0.5 * STEP)


def test_sequence_features():
    ll = _route([0, 1, 30])
    prob = np.array([0.6, 0.3, 0.1])
    x = sequence_features(ll, prob, 10, cost=np.array([0.1, 0.2, 0.05]), history_cost=0.4)
    assert x.shape == (len(SEQUENCE),)
    assert x[0] == pytest.approx(np.log(0.9 / 0.1))  # belief within 35 m of the best
    assert x[1] == pytest.approx(np.log(0.9) - np.log(0.1 + 1e-9))
    assert x[2] == pytest.approx(np.log(10))
    assert x[3] == 0.0  # the last burst's own best (cost 0.05, 300 m away) disagrees
    assert x[4] == 0.4  # how well the queries matched, whatever the belief
    assert x[5] == pytest.approx(x[0])  # no recent window: the belief itself
    assert x[6] == pytest.approx(0.1 - 0.05)  # the estimate's place fits the burst 0.05 worse
    assert history_cost([np.array([0.3, 0.5]), np.array([0.1])]) == pytest.approx(0.2)


def test_recent_window_sees_a_kidnap():
    """The long belief holds the old place; the last queries' own belief moved to the new one:
    ``recent_logit`` is low though ``belief_logit`` is high."""
    ll = _route([0, 1, 30])
    long, recent = np.array([0.9, 0.05, 0.05]), np.array([0.02, 0.02, 0.96])
    x = sequence_features(ll, long, 10, np.array([0.3, 0.3, 0.1]), 0.3, recent_prob=recent)
    assert x[0] > 2 and x[5] < -2 and x[6] == pytest.approx(0.2)


def _observations(places, n):
    """``n`` queries 1 s apart, each with candidates at ``places``; the first half best
    matched at candidate 0, the rest at candidate 2 (a jump)."""
    obs = []
    for i in range(n):
        cost = np.array([0.1, 0.5, 0.9]) if i < n // 2 else np.array([0.9, 0.5, 0.1])
        ll = _route(places)
        obs.append(Observation(t_s=float(i), ids=np.arange(3), latlon=ll, cost=cost))
    return obs


def test_recent_belief_is_the_last_queries_alone():
    obs = _observations([0, 50, 100], 10)
    params = SequenceParams()
    assert recent_belief(obs[:RECENT_N], params, "hmm") is None
    recent = recent_belief(obs, params, "hmm")
    assert np.allclose(recent, rank_last(obs[-RECENT_N:], params, "hmm")[1])
    assert np.argmax(recent) == 2
