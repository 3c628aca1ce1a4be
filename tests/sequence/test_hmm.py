"""The HMM forward filter and SeqSLAM on synthetic shortlists with known paths."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.errors import EvprError
from evpr.sequence import (
    Observation,
    SequenceParams,
    forward_filter,
    rank_last,
    seqslam_scores,
    transition_weights,
)

# A straight route of 60 places 10 m apart (north), in degrees.
LAT0, LON0 = -27.47, 153.02
N_PLACES = 60
STEP_M = 10.0
PLACES = np.stack([LAT0 + np.arange(N_PLACES) * STEP_M / 111_195.0, np.full(N_PLACES, LON0)], 1)


def _obs(t_s: float, costs: dict[int, float], positions: bool = True) -> Observation:
    ids = np.array(sorted(costs, key=costs.get))
    return Observation(
        t_s=t_s,
        ids=ids,
        latlon=PLACES[ids],
        cost=np.array([costs[i] for i in ids]),
        positions=ids.astype(float) if positions else None,
    )


def _noisy_walk(rng, truth: list[int], decoy_cost: float = 0.9, true_cost: float = 1.0, k=15):
    """Each query: the true place at ``true_cost`` (worse than the best decoy!) and k random
    decoys; one of them at ``decoy_cost``. Single queries are wrong; only the path is right."""
    out = []
    for n, place in enumerate(truth):
        decoys = rng.choice([p for p in range(N_PLACES) if abs(p - place) > 4], k, replace=False)
        costs = {int(d): 1.2 + 0.3 * rng.random() for d in decoys}
        costs[int(decoys[0])] = decoy_cost
        costs[int(place)] = true_cost
        out.append(_obs(float(n), costs))
    return out


@pytest.mark.parametrize("method", ["hmm", "seqslam"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_a_known_path_that_single_queries_miss(method, seed):
    rng = np.random.default_rng(seed)
    truth = list(range(10, 30))  # one place per second: 10 m/s
    obs = _noisy_walk(rng, truth)
    single = [o.ids[np.argmin(o.cost)] for o in obs]
    assert not any(s == t for s, t in zip(single, truth, strict=True))  # every single query wrong
    params = SequenceParams(max_speed_mps=15.0, temperature=0.1)
    right = 0
    for n in range(5, len(obs)):
        order, prob = rank_last(obs[n - 4 : n + 1], params, method)
        assert prob.shape == (len(obs[n]),) and np.isclose(prob.sum(), 1.0)
        right += obs[n].ids[order[0]] == truth[n]
    assert right >= len(obs) - 5 - 1, f"{method}: {right} of {len(obs) - 5}"


def test_one_query_is_its_own_ranking():
    o = _obs(0.0, {3: 0.5, 7: 0.2, 9: 0.9})
    order, prob = rank_last([o], SequenceParams(), "hmm")
    assert list(o.ids[order]) == [7, 3, 9]
    assert prob[order[0]] > prob[order[1]] > prob[order[2]]


def test_does_not_follow_a_jump_beyond_the_maximum_speed():
    """The robot sits near place 10; one query strongly prefers place 50 (400 m away, 1 s
    later): beyond 30 m/s, the filter keeps place 10."""
    hist = [_obs(float(t), {10: 0.2, 11: 0.3, 50: 1.0, 30: 1.1}) for t in range(5)]
    jump = _obs(5.0, {50: 0.1, 10: 0.6, 30: 1.0})
    params = SequenceParams(max_speed_mps=30.0, temperature=0.1, jump_probability=1e-3)
    post = forward_filter([*hist, jump], params)
    assert jump.ids[np.argmax(post.prob)] == 10
    assert post.length == 6
    # ... while a jump within reach (a place 20 m on) is followed
    near = _obs(5.0, {12: 0.1, 10: 0.6, 30: 1.0})
    post = forward_filter([*hist, near], params)
    assert near.ids[np.argmax(post.prob)] == 12


def test_relocalises_after_a_sustained_change():
    """Kidnapped: the queries consistently show place 50 from t=5 on; the jump probability
    lets the belief move there after a few queries."""
    before = [_obs(float(t), {10: 0.2, 50: 1.0}) for t in range(5)]
    after = [_obs(float(t), {50: 0.2, 10: 1.0}) for t in range(5, 15)]
    params = SequenceParams(temperature=0.1, jump_probability=1e-3)
    post = forward_filter(before + after, params)
    assert after[-1].ids[np.argmax(post.prob)] == 50


def test_transition_weights_reach_and_slack():
    a = _obs(0.0, {10: 0.1})
    b = _obs(1.0, {10: 0.1, 12: 0.2, 13: 0.3, 20: 0.4})  # 0, 20, 30, 100 m away
    w = transition_weights(a, b, SequenceParams(max_speed_mps=20, position_sigma_m=5))
    by_id = dict(zip(b.ids.tolist(), w[0].tolist(), strict=True))
    assert by_id[10] == pytest.approx(1.001) and by_id[12] == pytest.approx(1.001, abs=1e-3)
    assert by_id[13] == pytest.approx(np.exp(-0.5 * 2**2) + 1e-3, rel=0.05)  # 10 m over, 2 sigma
    assert by_id[20] == pytest.approx(1e-3, rel=1e-3)


def test_seqslam_follows_a_line_both_directions():
    rng = np.random.default_rng(0)
    for truth in (list(range(10, 25)), list(range(40, 25, -1))):
        obs = _noisy_walk(rng, truth)
        s = seqslam_scores(obs[-8:], SequenceParams())
        assert obs[-1].ids[np.argmin(s)] == truth[-1]


def test_seqslam_without_route_order_is_the_single_query():
    o1 = _obs(0.0, {3: 0.5, 7: 0.2}, positions=False)
    o2 = _obs(1.0, {3: 0.1, 7: 0.2}, positions=False)
    np.testing.assert_allclose(seqslam_scores([o1, o2]), o2.cost - o2.cost.min())


@pytest.mark.parametrize(
    "bad",
    [
        {"max_speed_mps": 0},
        {"temperature": -1},
        {"jump_probability": 1.0},
        {"seqslam_steps": 0},
        {"position_sigma_m": float("nan")},
        {"nonsense": 1},
    ],
)
def test_bad_parameters_are_named(bad):
    with pytest.raises(EvprError, match=next(iter(bad))):
        SequenceParams.from_dict(bad)


def test_bad_observations_are_refused():
    with pytest.raises(EvprError, match="at least one candidate"):
        Observation(0.0, np.array([], int), np.zeros((0, 2)), np.array([]))
    with pytest.raises(EvprError, match="finite"):
        Observation(0.0, np.array([1]), PLACES[[1]], np.array([np.nan]))
    with pytest.raises(EvprError, match="positions"):
        Observation(0.0, np.array([1, 2]), PLACES[[1]], np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="unknown sequence method"):
        rank_last([_obs(0.0, {1: 0.1})], method="viterbi")
