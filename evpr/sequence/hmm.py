"""A hidden Markov model over shortlist candidates, solved by the forward filter.

States at query ``n``: its shortlisted database images. The belief over them is

    b_n(j) ∝ e_n(j) · Σ_i b_{n-1}(i) · k(i, j)

- emission ``e_n(j) = exp(-(c_j - min c) / T)`` of the candidate's cost (squared descriptor
  distance, or the fused cost ``distance - logit / w`` of a re-ranked request);
- transition ``k(i, j) = exp(-½ (max(0, g_ij - v·dt) / σ)²) + ε``: ``g_ij`` the GPS distance
  between the two candidates, ``v`` the maximum speed, ``dt`` the time between the queries,
  ``σ`` the position slack and ``ε`` the jump probability (:class:`SequenceParams`).

A candidate never shortlisted before gets its prediction from the previous candidates near it
(by GPS), not by its identity, so shortlists of different images of the same place agree. The
transition is not normalised over the whole database (only shortlists are known): a place with
several shortlisted images gathers their belief, as a density would.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from evpr.sequence.observation import Observation
from evpr.sequence.params import SequenceParams


@dataclass(frozen=True)
class Posterior:
    """The belief over the last query's candidates.

    Attributes:
        prob: float64 (K,) posterior probabilities (sum 1), in the candidates' order.
        length: how many queries it rests on (the last one included).
    """

    prob: np.ndarray
    length: int


def emission(cost: np.ndarray, temperature: float) -> np.ndarray:
    """``exp(-(c - min c) / T)``: (K,) in (0, 1], 1 for the best candidate."""
    c = np.asarray(cost, dtype=np.float64)
    return np.exp(-(c - c.min()) / float(temperature))


def _emission(ob: Observation, temperature: float) -> np.ndarray:
    key = ("emission", float(temperature))
    e = ob.cache.get(key)
    if e is None:
        e = ob.cache[key] = emission(ob.cost, temperature)
    return e


def transition_weights(
    prev: Observation, cur: Observation, params: SequenceParams = SequenceParams()
) -> np.ndarray:
    """(K_prev, K_cur) weights ``k(i, j)`` in (0, 1 + ε] from GPS distance and elapsed time.

    Cached on ``cur`` (float32, one matrix per ``params``, for its latest ``prev``): in a
    session, each request computes only the transition to its new query.
    """
    hit = cur.cache.get(("transition", params))
    if hit is not None and hit[0] == prev.fingerprint:
        return hit[1]
    dt = abs(cur.t_s - prev.t_s)
    reach = params.max_speed_mps * dt
    g = prev.distances_m(cur)
    over = np.maximum(0.0, g - reach) / params.position_sigma_m
    w = (np.exp(-0.5 * over**2) + params.jump_probability).astype(np.float32)
    cur.cache[("transition", params)] = (prev.fingerprint, w)
    return w


def forward_filter(
    observations: Sequence[Observation], params: SequenceParams = SequenceParams()
) -> Posterior:
    """Belief over the last observation's candidates after filtering all of them, in order.

    Args:
        observations: the queries, oldest first (at least one); their times should not
            decrease (a pair out of order is treated as ``|dt|``).

    Returns:
        :class:`Posterior` over ``observations[-1]``'s candidates.
    """
    if not observations:
        raise ValueError("forward_filter needs at least one observation")
    b = _emission(observations[0], params.temperature)
    b = b / b.sum()
    for prev, cur in zip(observations[:-1], observations[1:], strict=True):
        pred = b @ transition_weights(prev, cur, params)
        b = pred * _emission(cur, params.temperature)
        total = b.sum()
        b = b / total if total > 0 else np.full(len(cur), 1.0 / len(cur))
    return Posterior(prob=b, length=len(observations))
