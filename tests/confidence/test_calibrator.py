"""The calibrator on synthetic scores: monotone, calibrated on held-out draws, serialisable."""

import json

import numpy as np
import pytest

from evpr.confidence.calibrator import (
    Calibrator,
    fit_logistic,
    fit_with_threshold,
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
