"""How well a confidence tells right answers from wrong ones (numpy only).

The field's precision metrics beside Recall@N: the precision-recall curve of thresholding a
confidence (VPR-Bench, Zaffar et al.), its area (average precision), recall at 99 % and 100 %
precision (the event-VPR line: Fischer & Milford 2020), the AUROC of right against wrong, and
the calibration of a probability (expected calibration error, Brier score).

Recall here is the share of *all* queries answered right at a threshold: a query whose answer
is withheld, or answered wrong, counts against it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Bins of the expected calibration error (equal width in [0, 1]).
ECE_BINS = 10


def _sorted(score: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scores descending, their labels, and where a threshold may cut (not inside ties)."""
    s = np.asarray(score, dtype=np.float64)
    y = np.asarray(right, dtype=bool)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in shape")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    cut = np.append(s[:-1] > s[1:], True) if len(s) else np.zeros(0, bool)
    return s, y, cut


def pr_curve(score: np.ndarray, right: np.ndarray) -> dict[str, list[float]]:
    """Precision and recall (share of all queries answered right) of every threshold, from the
    strictest: ``{"threshold", "precision", "recall"}``."""
    s, y, cut = _sorted(score, right)
    n = max(len(y), 1)
    tp = np.cumsum(y)
    answered = np.arange(1, len(y) + 1)
    return {
        "threshold": s[cut].tolist(),
        "precision": (tp / answered)[cut].tolist(),
        "recall": (tp / n)[cut].tolist(),
    }


def average_precision(score: np.ndarray, right: np.ndarray) -> float:
    """Area under the PR curve (average precision: the precision at each right answer, summed
    over the right answers and divided by all queries; 1.0 when every right answer ranks above
    every wrong one and all are right)."""
    c = pr_curve(score, right)
    r = np.array([0.0, *c["recall"]])
    return float(np.sum(np.diff(r) * np.array(c["precision"]))) if c["recall"] else float("nan")


def recall_at_precision(score: np.ndarray, right: np.ndarray, precision: float) -> float:
    """The most queries answered right (share of all) at a threshold whose answers reach
    ``precision``; 0 when none does."""
    c = pr_curve(score, right)
    ok = [r for p, r in zip(c["precision"], c["recall"], strict=True) if p >= precision - 1e-12]
    return float(max(ok)) if ok else 0.0


def auroc(score: np.ndarray, right: np.ndarray) -> float:
    """Probability that a right answer scores above a wrong one (ties count half); NaN
    without both."""
    s = np.asarray(score, dtype=np.float64)
    y = np.asarray(right, dtype=bool)
    pos, neg = s[y], s[~y]
    if not len(pos) or not len(neg):
        return float("nan")
    allv = np.concatenate([pos, neg])
    order = np.argsort(allv, kind="mergesort")
    ranks = np.empty(len(allv))
    sorted_v = allv[order]
    # average ranks over ties
    i = 0
    while i < len(sorted_v):
        j = i
        while j + 1 < len(sorted_v) and sorted_v[j + 1] == sorted_v[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    u = ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2
    return float(u / (len(pos) * len(neg)))


def expected_calibration_error(
    p: np.ndarray, right: np.ndarray, bins: int = ECE_BINS, weight: np.ndarray | None = None
) -> float:
    """Sum over equal-width probability bins of ``|mean p - share right| x bin share``
    (``weight``: (N,) what each answer counts in the means and the shares, default 1)."""
    p = np.asarray(p, dtype=np.float64)
    y = np.asarray(right, dtype=np.float64)
    if not len(p):
        return float("nan")
    w = np.ones(len(p)) if weight is None else np.asarray(weight, dtype=np.float64)
    b = np.minimum((p * bins).astype(int), bins - 1)
    err = 0.0
    for k in range(bins):
        m = b == k
        if m.any() and w[m].sum() > 0:
            gap = np.average(p[m], weights=w[m]) - np.average(y[m], weights=w[m])
            err += abs(gap) * w[m].sum() / w.sum()
    return float(err)


def brier(p: np.ndarray, right: np.ndarray) -> float:
    """Mean squared error of the probability against the 0/1 outcome."""
    p = np.asarray(p, dtype=np.float64)
    return float(np.mean((p - np.asarray(right, dtype=np.float64)) ** 2)) if len(p) else np.nan


def confidence_report(
    p: np.ndarray, right: np.ndarray, threshold: float | None = None, curve: bool = False
) -> dict[str, Any]:
    """Every metric of one method's answers: ``{"queries", "right", "pr_auc", "auroc",
    "recall_at_p99", "recall_at_p100", "ece", "brier"}``, and at ``threshold`` the fixes given,
    their precision and the share of queries fixed right; ``curve``: the PR curve too."""
    p = np.asarray(p, dtype=np.float64)
    y = np.asarray(right, dtype=bool)
    out: dict[str, Any] = {
        "queries": int(len(y)),
        "right": int(y.sum()),
        "pr_auc": average_precision(p, y),
        "auroc": auroc(p, y),
        "recall_at_p99": recall_at_precision(p, y, 0.99),
        "recall_at_p100": recall_at_precision(p, y, 1.0),
        "ece": expected_calibration_error(p, y),
        "brier": brier(p, y),
    }
    if threshold is not None:
        fix = p >= threshold
        out["threshold"] = float(threshold)
        out["fixes"] = int(fix.sum())
        out["fix_precision"] = float(y[fix].mean()) if fix.any() else float("nan")
        out["fix_recall"] = float((fix & y).sum() / max(len(y), 1))
    if curve:
        out["pr_curve"] = pr_curve(p, y)
    return out
