"""Recall@N, ground truth and chance level on hand-made cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evpr.learning.evaluation import protocol as P

# one degree of latitude is ~111.2 km: 1e-4 deg ~ 11.1 m
DEG_PER_M = 1.0 / 111_195.0


def _line(metres):
    """Positions along a meridian at the given distances (m) from (0, 0)."""
    return np.array([[m * DEG_PER_M, 0.0] for m in metres])


def test_ground_truth_radius():
    db = _line([0, 20, 34, 36, 100])
    q = _line([0])
    gt = P.ground_truth(q, db)
    assert gt.tolist() == [[True, True, True, False, False]]
    assert P.ground_truth(q, db, radius_m=50).sum() == 4


def _db_and_queries():
    """Database every 10 m along a meridian (0..190 m); queries at hand-picked places."""
    db = _line(np.arange(20) * 10.0)
    return db


def test_recall_known_answers():
    db = _db_and_queries()  # positives of a query at q m: database samples with |q - 10 i| <= 35
    q = _line([0.0, 100.0, 190.0, 5000.0])  # the last one has no positive
    ranked = np.array(
        [
            [2, 10, 11, 12],  # 20 m away: correct at rank 0
            [0, 1, 13, 5],  # 130 m -> 30 m: correct at rank 2
            [0, 1, 2, 3],  # never
            [0, 1, 2, 3],  # unanswerable: excluded
        ]
    )
    res = P.score_ranking(ranked, q, db, ns=(1, 3, 4, 30))
    assert res.recall == {
        1: pytest.approx(1 / 3),
        3: pytest.approx(2 / 3),
        4: pytest.approx(2 / 3),
        30: pytest.approx(2 / 3),
    }
    assert res.n_queries == 3 and res.n_unanswerable == 1
    # chance: positives 4/20 (0 m), 7/20 (100 m), 4/20 (190 m)
    assert res.chance[1] == pytest.approx((4 + 7 + 4) / 60)
    d = res.to_dict()
    assert d["n_unanswerable"] == 1 and set(d["recall"]) == {"1", "3", "4", "30"}
    # wrong first answers: database 0 (0 m) for the queries at 100 m and 190 m
    assert res.errors == 2 and d["errors"] == 2
    assert res.error_m == pytest.approx(145.0, abs=0.5) and d["error_m"] == res.error_m


def test_recall_padding_and_short_lists():
    db = _db_and_queries()
    q = _line([0.0, 100.0])
    ranked = np.array([[-1, 0], [15, -1]])  # padding never counts
    res = P.score_ranking(ranked, q, db, ns=(1, 2, 30))
    assert res.recall == {1: 0.0, 2: 0.5, 30: 0.5}
    # both first answers are wrong; only the real one (database 15 at 150 m, for the query
    # at 100 m) has a distance
    assert res.errors == 2 and res.error_m == pytest.approx(50.0, abs=0.5)


def test_error_profile_without_errors():
    db = _db_and_queries()
    res = P.score_ranking(np.array([[0, 1]]), _line([5.0]), db, ns=(1,))
    assert res.errors == 0 and math.isnan(res.error_m)


def test_chance_level_and_chance_recall():
    pos = np.zeros((2, 10), bool)
    pos[0, :2] = True  # 2 of 10 -> 0.2
    pos[1, :5] = True  # 5 of 10 -> 0.5
    assert P.chance_level(pos) == pytest.approx(0.35)
    ch = P.chance_recall(pos, ns=(1, 2, 6, 30))
    assert ch[1] == pytest.approx(0.35)
    # query 0: miss with 2 draws = (8/10)(7/9); query 1: (5/10)(4/9)
    want2 = 1 - ((8 / 10) * (7 / 9) + (5 / 10) * (4 / 9)) / 2
    assert ch[2] == pytest.approx(want2)
    # 6 draws among 10 with 5 positives always hit one; with 2 positives miss = C(8,6)/C(10,6)
    want6 = 1 - (math.comb(8, 6) / math.comb(10, 6)) / 2
    assert ch[6] == pytest.approx(want6)
    assert ch[30] == pytest.approx(1.0)  # the whole database


def test_chance_recall_matches_random_rankings():
    rng = np.random.default_rng(0)
    db = _line(rng.uniform(0, 1000, 40))
    q = _line(rng.uniform(0, 1000, 10))
    pos = P.ground_truth(q, db)
    keep = pos.any(axis=1)
    reps = 300
    ranked = np.stack([rng.permutation(40) for _ in range(int(keep.sum()) * reps)])
    emp = P.score_ranking(ranked, np.repeat(q[keep], reps, axis=0), db, ns=(1, 5))
    ch = P.chance_of(q, db, ns=(1, 5))
    assert ch == P.chance_recall(pos[keep], ns=(1, 5))
    assert emp.recall[1] == pytest.approx(ch[1], abs=0.03)
    assert emp.recall[5] == pytest.approx(ch[5], abs=0.03)


def test_scenarios():
    assert P.scenario_of("sunset1") == "sunset"
    assert P.scenario_of("sunset2") == "sunset"
    assert P.scenario_of("night") == "night"
    assert P.scenario_of("route-3") == "route"
    got = P.order_scenarios(["night", "sunset", "daytime", "zeta", "alpha", "sunset"])
    assert got == ["daytime", "sunset", "night", "alpha", "zeta"]
