"""A calibrated probability that an answer is right, and the threshold that makes it a fix.

:class:`Calibrator` is a logistic regression (Platt scaling over several inputs) on the
standardised features of :mod:`evpr.confidence.features`: ``p = sigmoid(b + coef . z)``. It is
monotone in each feature, fitted in closed-form Newton steps with a small ridge penalty, and
serialised to plain JSON (``model.json``'s ``calibration``), so the service evaluates it
without any learning library.

:func:`fit_with_threshold` also chooses the fix threshold for a target precision, on
cross-fitted probabilities (each fold's probability comes from a calibrator that did not see
it), so the threshold is not chosen on the very fit it thresholds; given the off-map
examples and a budget (:data:`OFF_MAP_BUDGET`), it is raised until no more than that share of
them would get a fix (:func:`fix_threshold`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evpr.core.errors import EvprError

FORMAT = "evpr-calibrator/1"
#: Ridge penalty on the standardised coefficients (per example: it fades as data grows).
RIDGE = 1.0
#: The precision a fix must reach on val unless told otherwise (issue: 0.99).
TARGET_PRECISION = 0.99
#: The most of the off-map examples a fix threshold may let through (issue: <= 1 % of the
#: queries from off the map get a fix), besides the target precision.
OFF_MAP_BUDGET = 0.01


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -60.0, 60.0)))


def feature_rows(x: np.ndarray, names: tuple[str, ...]) -> tuple[np.ndarray, bool]:
    """``(x as float64 (N, F), whether one row (F,) was given)``; :class:`EvprError` unless
    ``x`` has one column per feature of ``names``."""
    x = np.asarray(x, dtype=np.float64)
    one = x.ndim == 1
    x = np.atleast_2d(x)
    if x.shape[1] != len(names):
        raise EvprError(
            f"calibrator: {x.shape[1]} features given, it was fitted on "
            f"{len(names)} ({', '.join(names)})"
        )
    return x, one


@dataclass(frozen=True)
class Calibrator:
    """``p_correct = sigmoid(intercept + coef . (x - mean) / scale)`` over named features."""

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    coef: tuple[float, ...]
    intercept: float
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """float64 (N,) probabilities of features ``x`` (N, F), or a float of one (F,)."""
        x, one = feature_rows(x, self.features)
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale)
        p = sigmoid(self.intercept + z @ np.asarray(self.coef))
        return float(p[0]) if one else p

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "kind": "logistic",
            "features": list(self.features),
            "mean": list(self.mean),
            "scale": list(self.scale),
            "coef": list(self.coef),
            "intercept": self.intercept,
            **self.info,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Calibrator:
        """Parse :meth:`to_dict`'s output; :class:`EvprError` naming what is wrong."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise EvprError(f"not a calibrator of format {FORMAT!r}")
        try:
            names = tuple(str(v) for v in d["features"])
            arrays = [tuple(float(v) for v in d[k]) for k in ("mean", "scale", "coef")]
            intercept = float(d["intercept"])
        except (KeyError, TypeError, ValueError) as exc:
            raise EvprError(f"calibrator: bad or missing field ({exc})") from None
        if any(len(a) != len(names) for a in arrays) or not all(
            math.isfinite(v) for a in arrays for v in a
        ):
            raise EvprError("calibrator: mean, scale and coef must be finite, one per feature")
        if any(v <= 0 for v in arrays[1]):
            raise EvprError("calibrator: every scale must be > 0")
        core = {"format", "kind", "features", "mean", "scale", "coef", "intercept"}
        info = {k: v for k, v in d.items() if k not in core}
        return cls(names, *arrays, intercept, info)

    @property
    def threshold(self) -> float | None:
        """The fix threshold chosen with it (None: not chosen)."""
        t = self.info.get("threshold")
        return float(t) if isinstance(t, (int, float)) else None


def fit_logistic(
    x: np.ndarray,
    y: np.ndarray,
    names: tuple[str, ...],
    ridge: float = RIDGE,
    steps: int = 50,
    weight: np.ndarray | None = None,
) -> Calibrator:
    """Logistic regression of labels ``y`` (N,) bool on features ``x`` (N, F) by Newton steps
    (``weight``: (N,) per-example weights, default 1).

    Raises:
        EvprError: no example of either label (nothing to calibrate against).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] != len(y) or x.shape[1] != len(names):
        raise EvprError(f"calibrator: features {x.shape} do not fit {len(y)} labels, {names}")
    n_pos = int(y.sum())
    if n_pos < 1 or len(y) - n_pos < 1:
        raise EvprError(
            f"calibrator: needs right and wrong answers to fit on, got {n_pos} right of {len(y)}"
        )
    wt = np.ones(len(y)) if weight is None else np.asarray(weight, dtype=np.float64)
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = np.hstack([np.ones((len(x), 1)), (x - mean) / scale])
    penalty = np.full(z.shape[1], float(ridge))
    penalty[0] = 0.0  # no penalty on the intercept
    beta = np.zeros(z.shape[1])
    for _ in range(steps):
        p = sigmoid(z @ beta)
        grad = z.T @ (wt * (p - y)) + penalty * beta
        hess = (z * (wt * p * (1 - p))[:, None]).T @ z + np.diag(penalty + 1e-9)
        delta = np.linalg.solve(hess, grad)
        beta -= delta
        if np.abs(delta).max() < 1e-8:
            break
    return Calibrator(
        names, tuple(mean.tolist()), tuple(scale.tolist()), tuple(beta[1:].tolist()), float(beta[0])
    )


def stratified_folds(labels: np.ndarray, folds: int, seed: int = 0) -> np.ndarray:
    """int (N,) fold of each example, ``0..folds-1``, dealt at random within each label."""
    labels = np.asarray(labels)
    rng = np.random.default_rng(seed)
    fold = np.empty(len(labels), np.int64)
    for label in np.unique(labels):
        rows = np.flatnonzero(labels == label)
        fold[rows] = rng.permutation(len(rows)) % folds
    return fold


def cross_fitted(
    x: np.ndarray,
    y: np.ndarray,
    names: tuple[str, ...],
    folds: int = 5,
    seed: int = 0,
    weight: np.ndarray | None = None,
) -> np.ndarray:
    """Out-of-fold probabilities (N,): each fold predicted by a fit on the others (folds
    stratified by label, so each fit sees both; ``folds`` <= the rarer label's count)."""
    y = np.asarray(y, dtype=bool)
    fold = stratified_folds(y.astype(np.int64), folds, seed)
    out = np.empty(len(y))
    for f in range(folds):
        test = fold == f
        w = None if weight is None else weight[~test]
        out[test] = fit_logistic(x[~test], y[~test], names, weight=w).predict(x[test])
    return out


def threshold_for_precision(
    p: np.ndarray, y: np.ndarray, target: float, weight: np.ndarray | None = None
) -> float:
    """The lowest threshold ``t`` whose answers ``p >= t`` reach precision ``target`` (the most
    answers at that precision; ``weight``: what each answer counts, default 1), never below
    0.5 (a fix is more likely right than wrong); ``1.0`` when no threshold reaches it."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y, dtype=bool)
    if not len(p):
        return 1.0
    w = np.ones(len(p)) if weight is None else np.asarray(weight, dtype=np.float64)
    order = np.argsort(-p, kind="stable")
    ps, ys, ws = p[order], y[order], w[order]
    precision = np.cumsum(ys * ws) / np.cumsum(ws)
    cut = np.append(ps[:-1] > ps[1:], True)  # a threshold cannot split tied probabilities
    ok = np.flatnonzero(cut & (precision >= target))
    if not len(ok):
        return 1.0
    return float(max(0.5, ps[ok[-1]]))


def threshold_for_off_map(p_off: np.ndarray, budget: float) -> float:
    """The lowest threshold that lets at most ``budget`` (a share, 0..1) of the off-map
    examples' probabilities ``p_off`` through (``p >= t``); 0 when there are none."""
    p = np.sort(np.asarray(p_off, dtype=np.float64))[::-1]
    allowed = int(np.floor(float(budget) * len(p) + 1e-9))
    if allowed >= len(p):
        return 0.0
    return float(min(1.0, np.nextafter(p[allowed], np.inf)))


def fix_threshold(
    p: np.ndarray,
    y: np.ndarray,
    target: float,
    weight: np.ndarray | None = None,
    off_map: np.ndarray | None = None,
    off_map_budget: float | None = None,
    groups: np.ndarray | None = None,
) -> dict[str, float]:
    """``{"threshold", "threshold_precision", "threshold_off_map"}``: the fix threshold of
    cross-fitted probabilities ``p``, the higher of :func:`threshold_for_precision` (``target``
    over every example, ``weight``-ed) and :func:`threshold_for_off_map` (at most
    ``off_map_budget`` of the examples ``off_map`` fixed; none: no such bound). With
    ``groups`` (N,) (e.g. the database each example was ranked against) the budget holds in
    every group, not only pooled."""
    t_prec = threshold_for_precision(p, y, target, weight)
    t_off = 0.0
    if off_map is not None and off_map_budget is not None and np.any(off_map):
        p, off = np.asarray(p), np.asarray(off_map, dtype=bool)
        g = np.zeros(len(p), np.int64) if groups is None else np.asarray(groups)
        t_off = max(
            threshold_for_off_map(p[off & (g == k)], off_map_budget) for k in np.unique(g[off])
        )
    return {"threshold": max(t_prec, t_off), "threshold_precision": t_prec,
            "threshold_off_map": t_off}  # fmt: skip


def fit_with_threshold(
    x: np.ndarray,
    y: np.ndarray,
    names: tuple[str, ...],
    target_precision: float = TARGET_PRECISION,
    info: dict[str, Any] | None = None,
    weight: np.ndarray | None = None,
    off_map: np.ndarray | None = None,
    off_map_budget: float | None = None,
    groups: np.ndarray | None = None,
) -> Calibrator:
    """:func:`fit_logistic` on everything (``weight``: per-example weights, of the fit and of
    the precision), with the fix threshold for ``target_precision`` (and at most
    ``off_map_budget`` of the examples ``off_map`` fixed, in each of ``groups``) chosen on
    cross-fitted probabilities (:func:`cross_fitted`, :func:`fix_threshold`); ``info`` is
    kept with it (what it was fitted on)."""
    y = np.asarray(y, dtype=bool)
    folds = int(min(5, y.sum(), (~y).sum()))
    if folds >= 2:
        oof = cross_fitted(x, y, names, folds, weight=weight)
    else:
        oof = fit_logistic(x, y, names, weight=weight).predict(x)
    chosen = fix_threshold(oof, y, target_precision, weight, off_map, off_map_budget, groups)
    cal = fit_logistic(x, y, names, weight=weight)
    extra = {
        **chosen,
        "target_precision": float(target_precision),
        **({"off_map_budget": float(off_map_budget)} if off_map_budget is not None else {}),
        "examples": int(len(y)),
        "right": int(y.sum()),
        **(info or {}),
    }
    return Calibrator(cal.features, cal.mean, cal.scale, cal.coef, cal.intercept, extra)
