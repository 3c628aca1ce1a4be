"""The two-factor calibrator on synthetic draws: a probability, calibrated on held-out draws,
serialisable, parsed by kind, and served to older calibrators' feature subsets."""

import json

import numpy as np
import pytest

from evpr.confidence.calibrator import fit_with_threshold
from evpr.confidence.features import SEQUENCE
from evpr.confidence.metrics import auroc, expected_calibration_error
from evpr.confidence.product import (
    ProductCalibrator,
    fit_product,
    fit_product_with_threshold,
    parse_calibrator,
)
from evpr.confidence.served import Calibration
from evpr.core.errors import EvprError

NAMES = ("match", "belief")


def _draws(n: int, seed: int):
    """Off the map (a third) the queries match badly (``match`` low) and are always wrong; on
    it an answer is right with probability sigmoid(2 * belief), whatever ``match`` is. A
    single logistic must trade one against the other; the product need not."""
    rng = np.random.default_rng(seed)
    off = rng.random(n) < 1 / 3
    match = np.where(off, rng.normal(-1.5, 1.0, n), rng.normal(1.0, 1.0, n))
    belief = rng.normal(0.5, 1.5, n)
    right = ~off & (rng.random(n) < 1 / (1 + np.exp(-2 * belief)))
    return np.stack([match, belief], 1), right, off


@pytest.mark.parametrize("seed", [0, 1])
def test_calibrated_on_held_out_draws_and_ahead_of_one_logistic(seed):
    x, y, off = _draws(6000, seed)
    tr, te = slice(0, 3000), slice(3000, None)
    cal = fit_product(x[tr], y[tr], off[tr], NAMES, ("match",), ("belief",))
    p = cal.predict(x[te])
    assert np.all((p > 0) & (p < 1))
    assert expected_calibration_error(p, y[te]) < 0.04
    one = fit_with_threshold(x[tr], y[tr], NAMES).predict(x[te])
    assert auroc(p, y[te]) > auroc(one, y[te])
    # monotone in each factor's own feature
    grid = np.linspace(-3, 3, 40)
    assert np.all(np.diff(cal.predict(np.stack([grid, np.zeros(40)], 1))) > 0)
    assert np.all(np.diff(cal.predict(np.stack([np.zeros(40), grid], 1))) > 0)


def test_threshold_round_trip_and_kinds():
    x, y, off = _draws(3000, 2)
    cal = fit_product_with_threshold(x, y, off, NAMES, NAMES, NAMES, 0.95, {"order": "seq"})
    assert 0.5 <= cal.threshold <= 1.0 and cal.info["order"] == "seq"
    fixed = cal.predict(x) >= cal.threshold
    assert y[fixed].mean() >= 0.93 and (fixed & off).mean() < 0.01
    d = json.loads(json.dumps(cal.to_dict()))
    assert d["kind"] == "product"
    again = parse_calibrator(d)
    assert isinstance(again, ProductCalibrator) and again.threshold == cal.threshold
    assert np.allclose(again.predict(x), cal.predict(x))
    logistic = fit_with_threshold(x, y, NAMES).to_dict()
    assert parse_calibrator(logistic).features == NAMES  # the kind defaults to logistic
    with pytest.raises(EvprError, match="not among"):
        parse_calibrator({**d, "features": ["match"]})
    with pytest.raises(EvprError, match="bad or missing field"):
        parse_calibrator({k: v for k, v in d.items() if k != "place"})
    with pytest.raises(EvprError, match="1 features given, it was fitted on 2"):
        again.predict(np.zeros((2, 1)))


def test_an_earlier_versions_sequence_calibrator_still_serves():
    """A model.json fitted on the first five sequence features (before the kidnap checks) is
    served on its own columns of this version's feature vector."""
    old = SEQUENCE[:5]
    rng = np.random.default_rng(3)
    x = rng.normal(size=(400, len(SEQUENCE)))
    y = x[:, 0] + rng.normal(size=400) > 0
    cal = fit_with_threshold(x[:, :5], y, old)
    block = {"sequence": {"seqslam_distance": cal.to_dict()}}
    served, why = Calibration.from_block(block).session("seqslam", "distance")
    assert why is None and served.features == SEQUENCE
    assert np.allclose(served.predict(x), cal.predict(x[:, :5]))
    assert served.threshold == cal.threshold
    other = {"sequence": {"seqslam_distance": {**cal.to_dict(), "features": ["a", *old[1:]]}}}
    parsed = Calibration.from_block(other)
    assert parsed.session("seqslam", "distance")[0] is None
    assert "fitted on the features a" in parsed.session("seqslam", "distance")[1]
