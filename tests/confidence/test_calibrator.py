"""The calibrator on synthetic scores: monotone, calibrated on held-out draws, serialisable."""

import json

import numpy as np
import pytest

from evpr.confidence.calibrator import (
    Calibrator,
    fit_logistic,
    fit_with_threshold,
    fix_threshold,
    threshold_for_off_map,
    threshold_for_precision,
)
from evpr.confidence.metrics import confidence_report, expected_calibration_error
from evpr.core.errors import EvprError


def _draws(n: int, seed: int, coef=(2.0, -1.0), intercept=0.5):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, len(coef)))
    p = 1 / (1 + np.exp(-(x @ np.asarray(coef) + intercept)))
    return x, rng.random(n) < p, p


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_calibrated_on_held_out_draws(seed):
    x, y, _ = _draws(4000, seed)
    cal = fit_logistic(x[:2000], y[:2000], ("a", "b"))
    p = cal.predict(x[2000:])
    assert expected_calibration_error(p, y[2000:]) < 0.04
    assert cal.coef[0] > 0 > cal.coef[1]  # the signs of the true model


def test_monotone_in_each_feature():
    x, y, _ = _draws(2000, 3)
    cal = fit_logistic(x, y, ("a", "b"))
    grid = np.linspace(-3, 3, 50)
    up = cal.predict(np.stack([grid, np.zeros(50)], axis=1))
    down = cal.predict(np.stack([np.zeros(50), grid], axis=1))
    assert np.all(np.diff(up) > 0) and np.all(np.diff(down) < 0)


def test_round_trip_and_bad_dicts():
    x, y, _ = _draws(500, 4)
    cal = fit_with_threshold(x, y, ("a", "b"), info={"order": "rerank"})
    again = Calibrator.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert np.allclose(again.predict(x), cal.predict(x))
    assert again.info["order"] == "rerank" and again.threshold == cal.threshold
    d = cal.to_dict()
    for bad in ({**d, "format": "x"}, {**d, "scale": [0.0, 1.0]}, {**d, "coef": [1.0]}, {}):
        with pytest.raises(EvprError):
            Calibrator.from_dict(bad)
    with pytest.raises(EvprError, match="1 features given, it was fitted on 2"):
        Calibrator.from_dict(d).predict(np.zeros((3, 1)))


def test_needs_both_labels():
    with pytest.raises(EvprError, match="needs right and wrong answers"):
        fit_logistic(np.zeros((10, 1)), np.ones(10, bool), ("a",))


def test_threshold_reaches_the_target_precision():
    p = np.array([0.99, 0.98, 0.97, 0.9, 0.8, 0.7, 0.6, 0.55])
    y = np.array([1, 1, 1, 1, 0, 1, 0, 0], bool)
    assert threshold_for_precision(p, y, 1.0) == 0.9  # the most answers at precision 1
    assert threshold_for_precision(p, y, 5 / 6) == 0.7
    assert threshold_for_precision(p, ~y, 0.99) == 1.0  # none reaches it: no fix
    # ties are never split: both 0.9s are in or out together
    assert threshold_for_precision(np.array([0.95, 0.9, 0.9]), np.array([1, 1, 0], bool), 1) == 0.95


def test_fit_with_threshold_holds_its_precision_out_of_sample():
    x, y, _ = _draws(6000, 5, coef=(3.0, 0.0), intercept=1.0)
    cal = fit_with_threshold(x[:3000], y[:3000], ("a", "b"), target_precision=0.95)
    rep = confidence_report(cal.predict(x[3000:]), y[3000:], cal.threshold)
    assert rep["fix_precision"] >= 0.93 and rep["fixes"] > 500


def test_threshold_for_off_map_lets_at_most_the_budget_through():
    p_off = np.array([0.99, 0.97, 0.95, 0.9, 0.5, 0.4, 0.3, 0.2, 0.1, 0.0])
    t = threshold_for_off_map(p_off, 0.1)  # one of ten may pass: the 0.99 one, not the 0.97
    assert 0.97 < t <= 0.99 and (p_off >= t).sum() == 1
    assert (p_off >= threshold_for_off_map(p_off, 0.0)).sum() == 0
    assert threshold_for_off_map(p_off, 1.0) == 0.0  # no bound
    assert threshold_for_off_map(np.zeros(0), 0.01) == 0.0
    assert threshold_for_off_map(np.ones(3), 0.0) == 1.0  # nothing can pass: never above 1


def test_fix_threshold_is_the_higher_of_precision_and_off_map_budget():
    p = np.array([0.99, 0.98, 0.97, 0.96, 0.9, 0.8])
    y = np.array([1, 0, 1, 1, 1, 0], bool)
    off = np.array([0, 1, 0, 0, 0, 1], bool)  # the wrong 0.98 is an off-map example
    loose = fix_threshold(p, y, 0.75)
    assert loose["threshold"] == loose["threshold_precision"] == 0.9
    tight = fix_threshold(p, y, 0.75, off_map=off, off_map_budget=0.0)
    assert tight["threshold_precision"] == 0.9 and tight["threshold"] == tight["threshold_off_map"]
    assert 0.98 < tight["threshold"] <= 0.99  # the off-map 0.98 no longer passes


def test_the_budget_holds_in_every_group():
    """Pooled, one of 20 off-map examples may pass; per group (two of 10), none may: the
    high one of the second group is held back."""
    p = np.r_[np.linspace(0.1, 0.5, 10), np.linspace(0.1, 0.5, 9), 0.97, 0.99, 0.98]
    y = np.r_[np.zeros(20, bool), True, True]
    off = np.r_[np.ones(20, bool), False, False]
    groups = np.r_[np.zeros(10), np.ones(10), 0, 1]
    pooled = fix_threshold(p, y, 0.5, off_map=off, off_map_budget=0.05)
    each = fix_threshold(p, y, 0.5, off_map=off, off_map_budget=0.05, groups=groups)
    assert pooled["threshold_off_map"] <= 0.97 < each["threshold_off_map"]
    assert ((p >= each["threshold"]) & off).sum() == 0 and (p >= pooled["threshold"])[
        off
    ].sum() == 1


def test_off_map_budget_holds_out_of_sample():
    """Off-map draws that score like on-map ones (only the first feature, shifted, tells them
    apart): at a loose precision target nearly half of new off-map draws get a fix; with a
    budget of 1 % about that share does."""
    rng = np.random.default_rng(7)

    def draws(n):
        off = rng.random(n) < 0.2
        x = rng.normal(size=(n, 2)) + np.where(off[:, None], [0.0, 0.0], [1.0, 0.0])
        y = ~off & (rng.random(n) < 1 / (1 + np.exp(-(4 * x[:, 1] + 3))))
        return x, y, off

    x, y, off = draws(6000)
    xt, _, offt = draws(6000)
    free = fit_with_threshold(x, y, ("a", "b"), 0.8)
    capped = fit_with_threshold(x, y, ("a", "b"), 0.8, off_map=off, off_map_budget=0.01)
    assert capped.info["off_map_budget"] == 0.01
    assert capped.threshold > free.threshold == free.info["threshold_precision"]
    rate = lambda cal: (cal.predict(xt[offt]) >= cal.threshold).mean()  # noqa: E731
    assert rate(free) > 0.3 and rate(capped) <= 0.02
