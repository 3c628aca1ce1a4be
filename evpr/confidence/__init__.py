"""Whether an answer is right: its features, a calibrated ``p_correct``, the fix decision, and
the precision metrics that judge them (numpy only; training, evaluation and the service share
it). See ``docs/confidence.md``."""

from evpr.confidence.calibrator import (
    TARGET_PRECISION,
    Calibrator,
    fit_logistic,
    fit_with_threshold,
    threshold_for_precision,
)
from evpr.confidence.features import (
    BURST_RERANK,
    BURST_RETRIEVAL,
    SEQUENCE,
    burst_features,
    competitor,
    sequence_features,
    served_order,
)
from evpr.confidence.location import estimate_location, match_weights
from evpr.confidence.metrics import confidence_report

__all__ = [
    "BURST_RERANK",
    "BURST_RETRIEVAL",
    "SEQUENCE",
    "TARGET_PRECISION",
    "Calibrator",
    "burst_features",
    "competitor",
    "confidence_report",
    "estimate_location",
    "fit_logistic",
    "fit_with_threshold",
    "match_weights",
    "sequence_features",
    "served_order",
    "threshold_for_precision",
]
