"""SeqSLAM-style matching along a recorded route order (Milford & Wyeth, ICRA 2012).

Where the database images carry a route (sequence) id and a position along it (for example the
frame order of a traverse), a place ``j`` of the last query is scored by the best straight line
through the recent queries' cost matrices ending at it:

    S(j) = min_v mean_k  D_{n-k}(route_j, round(pos_j - v·k)),   k = 0 .. L-1

with ``v`` in ``[-max_step, +max_step]`` route positions per query (both directions: a robot may
drive the route backwards). ``D_m`` is query ``m``'s cost relative to its best candidate; a
position that query did not shortlist costs that query's worst shortlisted cost (the shortlist
is all the service keeps). Lower is better.

Where it fails: the line assumes a roughly constant speed and query rate over the sequence (a
stop-and-go robot breaks it; the HMM does not assume it), and only images of the same route are
chained (a database without route order gets the single-query cost).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evpr.sequence.observation import Observation, route_keys
from evpr.sequence.params import SequenceParams


def seqslam_scores(
    observations: Sequence[Observation], params: SequenceParams = SequenceParams()
) -> np.ndarray:
    """(K,) line scores of the last observation's candidates (lower is better).

    Candidates without a position (NaN, or no ``positions``) keep their own relative cost.
    """
    if not observations:
        raise ValueError("seqslam_scores needs at least one observation")
    last = observations[-1]
    own = last.cost - last.cost.min()
    if last.positions is None or len(observations) == 1:
        return own
    routes = last.routes if last.routes is not None else np.zeros(len(last), dtype=np.int64)
    has = np.isfinite(last.positions)
    vel = np.linspace(-params.seqslam_max_step, params.seqslam_max_step, params.seqslam_steps)
    pos = np.where(has, last.positions, 0.0)
    total = np.repeat(own[:, None], len(vel), axis=1)  # (K, V)
    route_grid = np.repeat(routes[:, None], len(vel), 1)
    for k, ob in enumerate(reversed(observations[:-1]), start=1):
        fill = float(ob.cost.max() - ob.cost.min())
        table = ob.route_table
        if table is None or len(table[0]) == 0:
            total += fill
            continue
        keys, vals = table
        want = route_keys(route_grid, pos[:, None] - vel[None, :] * k)
        at = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
        total += np.where(keys[at] == want, vals[at], fill)
    scores = total.min(axis=1) / len(observations)
    return np.where(has, scores, own)
