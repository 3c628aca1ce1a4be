"""The calibrators as the service holds them: ``model.json``'s ``calibration`` block, parsed.

A model exported before ``p_correct`` has no block: :class:`Calibration` then says why, the
service logs it once and serves the old ``confidence`` with ``p_correct`` null.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evpr.confidence.calibrator import Calibrator
from evpr.confidence.features import BURST_RERANK, BURST_RETRIEVAL, SEQUENCE
from evpr.confidence.product import ProductCalibrator, columns, parse_calibrator
from evpr.core.errors import EvprError

NO_CALIBRATION = (
    "model.json has no 'calibration' (models exported before p_correct): answers carry "
    "p_correct null and the old confidence; re-export a checkpoint of a re-ranker stage to "
    "calibrate"
)


class FeatureSubset:
    """A calibrator fitted on some of the features this version computes (a model exported
    by an earlier version, before features were added): fed its own columns of the full
    vector ``names``, it answers as it did there."""

    def __init__(self, cal: Calibrator | ProductCalibrator, names: tuple[str, ...]):
        self.cal, self.features = cal, tuple(names)
        self.cols = columns(cal.features, self.features)
        self.info = cal.info

    @property
    def threshold(self) -> float | None:
        return self.cal.threshold

    def predict(self, x):
        return self.cal.predict(np.asarray(x, dtype=np.float64)[..., self.cols])


@dataclass(frozen=True)
class Calibration:
    """Parsed calibrators: ``retrieval``, ``rerank`` and ``sequence[f"{method}_{costs}"]``;
    ``reason`` says why one is missing (None: all there)."""

    retrieval: Calibrator | FeatureSubset | None = None
    rerank: Calibrator | FeatureSubset | None = None
    sequence: dict[str, Calibrator | ProductCalibrator | FeatureSubset] = field(
        default_factory=dict
    )
    target_precision: float | None = None
    reason: str | None = NO_CALIBRATION
    skipped: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_block(cls, block: dict[str, Any] | None) -> Calibration:
        """:class:`EvprError` naming the part of a present but malformed block."""
        if block is None:
            return cls()
        if not isinstance(block, dict):
            raise EvprError("'calibration' must be an object")

        def one(name: str, d: Any) -> Calibrator | ProductCalibrator:
            try:
                return parse_calibrator(d)
            except EvprError as exc:
                raise EvprError(f"'calibration.{name}': {exc}") from None

        seq = block.get("sequence") or {}
        if not isinstance(seq, dict):
            raise EvprError("'calibration.sequence' must be an object")
        skipped = {str(k): str(v) for k, v in (block.get("skipped") or {}).items()}
        parsed: dict[str, Any] = {}
        wanted = {"retrieval": BURST_RETRIEVAL, "rerank": BURST_RERANK}
        entries = [(k, block[k], wanted[k]) for k in wanted if k in block]
        entries += [(f"sequence/{k}", v, SEQUENCE) for k, v in seq.items()]
        for key, d, names in entries:
            cal = one(key.replace("/", "."), d)
            if cal.features != names and set(cal.features) <= set(names):
                cal = FeatureSubset(cal, names)  # an earlier version's: fewer features
            if cal.features != names:  # another version's features: not computed here
                skipped[key] = (
                    f"fitted on the features {', '.join(cal.features)}; this version computes "
                    f"{', '.join(names)}: re-export from a re-ranker stage of this version"
                )
                continue
            parsed[key] = cal
        tp = block.get("target_precision")
        return cls(
            retrieval=parsed.get("retrieval"),
            rerank=parsed.get("rerank"),
            sequence={k.split("/", 1)[1]: v for k, v in parsed.items() if "/" in k},
            target_precision=float(tp) if isinstance(tp, (int, float)) else None,
            reason=None,
            skipped=skipped,
        )

    def _missing(self, key: str, what: str) -> str:
        why = self.skipped.get(key)
        return f"no {what} calibrator in model.json" + (f" ({why})" if why else "")

    def burst(self, rerank: bool, depth: int, distance_weight: float, edge_weight: float):
        """``(calibrator | None, why not)`` for a single-burst answer served this way: the
        re-ranked one only at the weights it was fitted at."""
        if self.reason:
            return None, self.reason
        if not rerank:
            return self.retrieval, None if self.retrieval else self._missing(
                "retrieval", "retrieval"
            )
        cal = self.rerank
        if cal is None:
            return None, self._missing("rerank", "re-ranking")
        pol = cal.info.get("policy") or {}
        fitted = (float(pol.get("distance_weight", -1)), float(pol.get("edge_weight", -1)))
        if fitted != (float(distance_weight), float(edge_weight)):
            return None, (
                f"the re-ranking calibrator was fitted at distance weight {fitted[0]:g}, edge "
                f"weight {fitted[1]:g}; this answer used {distance_weight:g}, {edge_weight:g}"
            )
        return cal, None

    def session(self, method: str, costs: str):
        """``(calibrator | None, why not)`` for a sequence answer of ``method`` on ``costs``."""
        if self.reason:
            return None, self.reason
        cal = self.sequence.get(f"{method}_{costs}")
        key = f"sequence/{method}_{costs}"
        return cal, None if cal else self._missing(key, f"sequence ({method}, {costs} costs)")


def fix_decision(p: float | None, threshold: float | None, why_none: str | None) -> dict:
    """``{"p_correct", "fix", "fix_threshold", "fix_reason"}`` of an answer: a fix when
    ``p >= threshold``; without a calibrated ``p`` every answer is a fix, as before
    ``p_correct``, and ``fix_reason`` says why it is uncalibrated."""
    if p is None:
        return {"p_correct": None, "fix": True, "fix_threshold": None, "fix_reason": why_none}
    p = round(float(p), 4)
    fix = threshold is None or p >= threshold
    reason = None
    if not fix:
        reason = f"p_correct {p:.3f} is below the fix threshold {threshold:.3f}"
    return {"p_correct": p, "fix": fix, "fix_threshold": threshold, "fix_reason": reason}
