"""From sequence matching to a ranked list (the service pools it into a location with
``evpr.confidence.estimate_location``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evpr.sequence.hmm import forward_filter
from evpr.sequence.observation import Observation
from evpr.sequence.params import METHODS, SequenceParams
from evpr.sequence.seqslam import seqslam_scores


def rank_last(
    observations: Sequence[Observation],
    params: SequenceParams = SequenceParams(),
    method: str = "hmm",
) -> tuple[np.ndarray, np.ndarray]:
    """The last observation's candidates ranked by the sequence: ``(order, prob)``.

    Returns:
        order: int (K,) indices into ``observations[-1]``'s candidates, best first (ties keep
            the shortlist order).
        prob: float64 (K,) belief of each candidate (in the candidates' order, sum 1): the HMM
            posterior, or for SeqSLAM ``softmax(-score / temperature)``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown sequence method {method!r} (known: {', '.join(METHODS)})")
    if method == "hmm":
        prob = forward_filter(observations, params).prob
    else:
        s = seqslam_scores(observations, params)
        prob = np.exp(-(s - s.min()) / params.temperature)
        prob = prob / prob.sum()
    order = np.argsort(-prob, kind="stable")
    return order, prob
