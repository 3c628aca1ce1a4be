"""The precision metrics on rankings whose values are known by hand."""

import numpy as np
import pytest

from evpr.confidence.metrics import (
    auroc,
    average_precision,
    brier,
    confidence_report,
    expected_calibration_error,
    pr_curve,
    recall_at_precision,
)

# scores best first; right, right, wrong, right, wrong
SCORES = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
RIGHT = np.array([1, 1, 0, 1, 0], bool)


def test_pr_curve_by_hand():
    c = pr_curve(SCORES, RIGHT)
    assert c["precision"] == pytest.approx([1, 1, 2 / 3, 3 / 4, 3 / 5])
    assert c["recall"] == pytest.approx([0.2, 0.4, 0.4, 0.6, 0.6])  # share of all 5 queries


def test_average_precision_by_hand():
    # recall steps 0.2 at precisions 1, 1, then 0.2 at 3/4
    assert average_precision(SCORES, RIGHT) == pytest.approx(0.2 + 0.2 + 0.2 * 0.75)
    # perfect separation and all right: 1
    assert average_precision(SCORES, np.ones(5, bool)) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("precision", "expected"), [(1.0, 0.4), (0.99, 0.4), (0.75, 0.6), (0.5, 0.6)]
)
def test_recall_at_precision_by_hand(precision, expected):
    assert recall_at_precision(SCORES, RIGHT, precision) == pytest.approx(expected)


def test_recall_at_precision_none_reaches_it():
    assert recall_at_precision(SCORES, np.zeros(5, bool), 0.99) == 0.0


def test_ties_are_not_split():
    s = np.array([0.9, 0.9, 0.1])
    y = np.array([1, 0, 1], bool)
    assert recall_at_precision(s, y, 1.0) == 0.0  # the two 0.9s answer together: 1/2
    assert auroc(s, y) == pytest.approx(0.25)  # the tie counts half, 0.1 loses to 0.9


def test_auroc_by_hand():
    # right scores 0.9, 0.8, 0.6 against wrong 0.7, 0.5: pairs won 2 + 2 + 1 of 6
    assert auroc(SCORES, RIGHT) == pytest.approx(5 / 6)
    assert np.isnan(auroc(SCORES, np.ones(5, bool)))


def test_ece_and_brier_by_hand():
    p = np.array([0.95, 0.95, 0.15, 0.15])
    y = np.array([1, 0, 0, 0], bool)
    # bin 9: mean p 0.95, share right 0.5; bin 1: 0.15 vs 0: (0.45 + 0.15) / 2
    assert expected_calibration_error(p, y) == pytest.approx(0.3)
    assert brier(p, y) == pytest.approx((0.05**2 + 0.95**2 + 2 * 0.15**2) / 4)


def test_weighted_ece_by_hand():
    """Weights count in the bins' means and in their shares; all ones: the plain ECE."""
    p = np.array([0.95, 0.95, 0.15, 0.15])
    y = np.array([1, 0, 0, 0], bool)
    w = np.array([3.0, 1.0, 1.0, 1.0])
    # bin 9: mean p 0.95, share right 3/4, weight 4/6; bin 1: 0.15 vs 0, weight 2/6
    assert expected_calibration_error(p, y, weight=w) == pytest.approx(0.2 * 4 / 6 + 0.15 * 2 / 6)
    assert expected_calibration_error(p, y, weight=np.ones(4)) == pytest.approx(0.3)


def test_report_at_a_threshold():
    r = confidence_report(SCORES, RIGHT, threshold=0.75, curve=True)
    assert (r["fixes"], r["fix_precision"], r["fix_recall"]) == (2, 1.0, pytest.approx(0.4))
    assert r["recall_at_p100"] == pytest.approx(0.4) and "pr_curve" in r
