"""Fitting the calibrators on a synthetic ranked split: on-map and off-map examples, the
threshold, and that off-map queries in a small fixture get no fix."""

import numpy as np
import pytest

from evpr.confidence.features import SEQUENCE
from evpr.confidence.fitting import burst_examples, fit_calibration
from evpr.confidence.product import parse_calibrator
from evpr.confidence.ranked import Database, Policy, RankedSplit
from evpr.confidence.sessions import KIDNAPS, kidnapped_rows, sequence_examples

STEP = 10.0 / 111_195.0  # 10 m
M = 40  # database images, 10 m apart


def _db() -> np.ndarray:
    return np.stack([-27.47 + np.arange(M) * STEP, np.full(M, 153.02)], 1)


def _split(seed: int, good: float = 0.8) -> RankedSplit:
    """Queries at the database's places. A clear query's true place stands out; an ambiguous
    one's shares its dip with a look-alike elsewhere: their answers are right or wrong by
    chance, and the features say how clear the dip is."""
    rng = np.random.default_rng(seed)
    j = np.arange(M)
    ranked, sq, logits = (np.zeros((M, 30), int), np.zeros((M, 30)), np.zeros((M, 30)))
    for i in range(M):
        d = 0.8 + rng.normal(0, 0.02, M)
        if rng.random() < good:
            d -= 0.5 * np.exp(-np.abs(j - i) / 1.5)
        else:
            other = (i + rng.integers(10, M - 10)) % M
            d -= 0.2 * np.exp(-np.abs(j - i) / 1.5) + 0.2 * np.exp(-np.abs(j - other) / 1.5)
        order = np.argsort(d)[:30]
        ranked[i], sq[i] = order, d[order]
        logits[i] = 2.0 - 4.0 * d[order] + rng.normal(0, 0.1, 30)
    return RankedSplit(_db() + rng.normal(0, STEP / 5, (M, 2)), np.arange(M) * 0.5,
                       ranked, sq, logits, None)  # fmt: skip


def test_off_map_examples_leave_out_the_query_half():
    x, y, off = burst_examples(
        [_split(0)], Database.of_stretch(_db()), Policy(5, 8.0, 0.0), rerank=False
    )
    # each query on the map, and off it unless it lies at the map's edge (35-70 m from it)
    assert (~off).sum() == M and 0.7 * M <= off.sum() < M
    # off the map the right place is gone: only queries near the halves' border are right
    assert y[off].mean() < 0.1 and y[~off].mean() > 0.6


def test_sequence_sessions_enter_the_map():
    x, y, off = sequence_examples(
        [_split(1)],
        Database.of_stretch(_db()),
        Policy(5, 8.0, 0.0),
        "seqslam",
        fused=False,
        lengths=(5,),
        kidnaps=False,
    )
    assert x.shape[1] == len(SEQUENCE) and 2.5 * M < len(y) < 3 * M and 0.7 * M <= off.sum() < M
    assert y[~off].mean() > y[off].mean()


def test_kidnapped_sessions_are_on_map_examples():
    """With ``kidnaps`` each traverse adds one on-map session per kidnap of KIDNAPS."""
    args = ([_split(1)], Database.of_stretch(_db()), Policy(5, 8.0, 0.0), "seqslam", False)
    x0, y0, off0 = sequence_examples(*args, lengths=(5,), kidnaps=False)
    x1, y1, off1 = sequence_examples(*args, lengths=(5,))
    runs = [kidnapped_rows(list(range(M)), a, b, 5)[0] for a, b in KIDNAPS]
    assert len(y1) - len(y0) == sum(len(r) for r in runs) and off1.sum() == off0.sum()


@pytest.mark.parametrize(("a", "b", "length"), [(0.5, 0.0, 5), (0.3, 0.8, 5), (0.1, 0.5, 20)])
def test_kidnapped_rows_jump_once(a, b, length):
    rows, cut = kidnapped_rows(list(range(100)), a, b, length)
    if int(a * 100) < length:
        assert rows == []
        return
    assert rows[:cut] == list(range(cut)) and rows[cut:] == list(range(int(b * 100), 100))


def test_fitted_calibrators_give_off_map_queries_no_fix():
    """Fitted on two routes, judged on a third: off-map queries of the fixture get no fix at
    the threshold chosen for precision 0.99, and the fixes given are right."""
    pol = Policy(5, 8.0, 0.0)
    block = fit_calibration(
        [([_split(2), _split(3)], Database.of_stretch(_db()))], pol, "synthetic"
    )
    assert set(block) >= {"retrieval", "rerank", "sequence", "target_precision"}
    assert block["off_map_budget"] == 0.01
    for order, rerank in (("retrieval", False), ("rerank", True)):
        cal = parse_calibrator(block[order])
        assert cal.info["policy"] == pol.to_dict() and cal.info["off_map"] > 0
        assert "off_map_budget" not in cal.info  # single bursts: the precision alone
        x, y, off = burst_examples([_split(4)], Database.of_stretch(_db()), pol, rerank)
        fix = cal.predict(x) >= cal.threshold
        assert (fix & off & ~y).sum() <= 1, order  # <= 1 of 40 off-map queries fixed wrongly
        assert fix.any() and y[fix].mean() >= 0.95
    assert {"seqslam_distance", "seqslam_fused", "hmm_distance"} <= set(block["sequence"])
    seq = parse_calibrator(block["sequence"]["seqslam_distance"])
    assert block["sequence"]["seqslam_distance"]["kind"] == "product"
    assert seq.info["off_map_budget"] == 0.01 and seq.threshold >= seq.info["threshold_off_map"]
    x, y, off = sequence_examples(
        [_split(4)], Database.of_stretch(_db()), pol, "seqslam", False, kidnaps=False
    )
    fix = seq.predict(x) >= seq.threshold
    assert (fix & off & ~y).mean() <= 0.02 and fix.any() and y[fix].mean() >= 0.95


def test_nothing_right_is_skipped_and_says_so():
    """Queries 1 km from every image: every answer is wrong, nothing to calibrate against."""
    sp = _split(5)
    sp.query_latlon = sp.query_latlon + np.array([100 * STEP, 0.0])
    db = Database.of_stretch(_db())
    block = fit_calibration([([sp], db)], Policy(5, 8.0, 0.0), "synthetic", sequence_methods=())
    assert "retrieval" not in block and "rerank" not in block
    assert block["skipped"]["retrieval"].startswith(f"0 right of {2 * M} answers")


def test_a_sequence_calibrator_of_one_logistic_keeps_the_off_map_budget(monkeypatch):
    """Every sequence answer on the map right (no place factor to fit): the sequence
    calibrator is one logistic, and its threshold still holds the off-map budget."""
    import evpr.confidence.fitting as fitting

    rng = np.random.default_rng(0)
    n = 400
    off = rng.random(n) < 0.5
    x = rng.normal(size=(n, len(SEQUENCE))) + np.where(off[:, None], 0.0, 1.0)

    def examples(splits, db, policy, method, fused):
        return x, ~off, off

    monkeypatch.setattr(fitting, "sequence_examples", examples)
    block = fit_calibration(
        [([_split(2)], Database.of_stretch(_db()))], Policy(5, 8.0, 0.0), "synthetic",
        sequence_methods=("seqslam",),
    )  # fmt: skip
    seq = block["sequence"]["seqslam_distance"]
    assert seq["kind"] == "logistic" and seq["off_map_budget"] == 0.01
    p = parse_calibrator(seq).predict(x)
    assert (p[off] >= seq["threshold"]).mean() <= 0.02
