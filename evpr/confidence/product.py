"""A two-factor calibrator: the probability of being on the map times that of the right place.

One logistic over every feature must trade "is the robot on the map at all" against "is this
the right one of the places on it" along a single line. For sequences that lets a low
``history_cost`` (every query matched well: on the map) outvote a belief of 35 % at the
estimate, and wrong answers reached p 0.97 (docs/confidence.md, "Two factors"). So:

    p_correct = P(on the map | on-map features) * P(right | on the map, place features)

- the **on-map factor** is a :class:`~evpr.confidence.calibrator.Calibrator` fitted on every
  example, labelled by whether the query's place is in the database (the off-map examples of
  :mod:`evpr.confidence.fitting` against the rest), with the off-map examples' prior weight;
- the **place factor** is one fitted on the on-map examples alone, labelled right or wrong.

Each factor is a logistic, monotone in each of its features; their product is a probability,
and monotone in each feature that only one of them reads, or that both weigh the same way.
The sequence calibrators let both read every feature (:data:`evpr.confidence.fitting.
SEQUENCE_ON_MAP`). ``model.json`` keeps it as
``{"format", "kind": "product", "features", "on_map", "place", ...}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evpr.confidence.calibrator import (
    FORMAT,
    TARGET_PRECISION,
    Calibrator,
    feature_rows,
    fit_logistic,
    fix_threshold,
    stratified_folds,
)
from evpr.core.errors import EvprError


def columns(wanted: tuple[str, ...], names: tuple[str, ...]) -> list[int]:
    """Positions of the features ``wanted`` among ``names``; :class:`EvprError` if one is missing."""
    missing = [n for n in wanted if n not in names]
    if missing:
        raise EvprError(f"calibrator: feature(s) {', '.join(missing)} not among {', '.join(names)}")
    return [names.index(n) for n in wanted]


@dataclass(frozen=True)
class ProductCalibrator:
    """``p_correct = on_map.predict(x[on_map cols]) * place.predict(x[place cols])`` over the
    named ``features`` (each factor reads a subset of them, by name)."""

    features: tuple[str, ...]
    on_map: Calibrator
    place: Calibrator
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        columns(self.on_map.features, self.features)
        columns(self.place.features, self.features)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """float64 (N,) probabilities of features ``x`` (N, F), or a float of one (F,)."""
        x, one = feature_rows(x, self.features)
        on = self.on_map.predict(x[:, columns(self.on_map.features, self.features)])
        place = self.place.predict(x[:, columns(self.place.features, self.features)])
        p = on * place
        return float(p[0]) if one else p

    @property
    def threshold(self) -> float | None:
        """The fix threshold chosen with it (None: not chosen)."""
        t = self.info.get("threshold")
        return float(t) if isinstance(t, (int, float)) else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "kind": "product",
            "features": list(self.features),
            "on_map": self.on_map.to_dict(),
            "place": self.place.to_dict(),
            **self.info,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProductCalibrator:
        """Parse :meth:`to_dict`'s output; :class:`EvprError` naming what is wrong."""
        try:
            names = tuple(str(v) for v in d["features"])
            on, place = d["on_map"], d["place"]
        except (KeyError, TypeError) as exc:
            raise EvprError(f"calibrator: bad or missing field ({exc})") from None
        core = {"format", "kind", "features", "on_map", "place"}
        info = {k: v for k, v in d.items() if k not in core}
        return cls(names, Calibrator.from_dict(on), Calibrator.from_dict(place), info)


def parse_calibrator(d: dict[str, Any]) -> Calibrator | ProductCalibrator:
    """A ``model.json`` calibrator of either kind (``logistic``, the default, or ``product``)."""
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise EvprError(f"not a calibrator of format {FORMAT!r}")
    if d.get("kind", "logistic") == "product":
        return ProductCalibrator.from_dict(d)
    return Calibrator.from_dict(d)


def fit_product(
    x: np.ndarray,
    right: np.ndarray,
    off_map: np.ndarray,
    names: tuple[str, ...],
    on_map_names: tuple[str, ...],
    place_names: tuple[str, ...],
    weight: np.ndarray | None = None,
) -> ProductCalibrator:
    """Both factors on examples ``x`` (N, F) named ``names``: the on-map one on every example
    (label: not ``off_map``; ``weight`` its per-example weights), the place one on the on-map
    examples (label: ``right``)."""
    x = np.asarray(x, dtype=np.float64)
    off = np.asarray(off_map, dtype=bool)
    on_cols, place_cols = columns(on_map_names, names), columns(place_names, names)
    on = fit_logistic(x[:, on_cols], ~off, on_map_names, weight=weight)
    place = fit_logistic(x[~off][:, place_cols], np.asarray(right, bool)[~off], place_names)
    return ProductCalibrator(tuple(names), on, place)


def fit_product_with_threshold(
    x: np.ndarray,
    right: np.ndarray,
    off_map: np.ndarray,
    names: tuple[str, ...],
    on_map_names: tuple[str, ...],
    place_names: tuple[str, ...],
    target_precision: float = TARGET_PRECISION,
    info: dict[str, Any] | None = None,
    weight: np.ndarray | None = None,
    off_map_budget: float | None = None,
    groups: np.ndarray | None = None,
) -> ProductCalibrator:
    """:func:`fit_product` on everything, with the fix threshold for ``target_precision`` (and
    at most ``off_map_budget`` of the off-map examples fixed, in each of ``groups``) chosen on
    cross-fitted probabilities (folds stratified by right and off the map, so each fit sees
    all of them), as :func:`~evpr.confidence.calibrator.fit_with_threshold` does."""
    y = np.asarray(right, dtype=bool)
    off = np.asarray(off_map, dtype=bool)
    w = np.ones(len(y)) if weight is None else np.asarray(weight, dtype=np.float64)
    strata = y.astype(np.int64) + 2 * off
    present = np.unique(strata)
    folds = int(min(5, *np.bincount(strata)[present]))
    if folds >= 2 and {0, 1, 2} <= set(present.tolist()):  # wrong, right, off the map
        oof = np.empty(len(y))
        fold = stratified_folds(strata, folds)
        for f in range(folds):
            test = fold == f
            cal = fit_product(x[~test], y[~test], off[~test], names, on_map_names,
                              place_names, w[~test])  # fmt: skip
            oof[test] = cal.predict(x[test])
    else:
        oof = fit_product(x, y, off, names, on_map_names, place_names, w).predict(x)
    cal = fit_product(x, y, off, names, on_map_names, place_names, w)
    extra = {
        **fix_threshold(oof, y, target_precision, w, off, off_map_budget, groups),
        "target_precision": float(target_precision),
        **({"off_map_budget": float(off_map_budget)} if off_map_budget is not None else {}),
        "examples": int(len(y)),
        "right": int(y.sum()),
        **(info or {}),
    }
    return ProductCalibrator(cal.features, cal.on_map, cal.place, extra)
