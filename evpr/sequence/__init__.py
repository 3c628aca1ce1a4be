"""Sequence matching: localise a moving robot from its recent queries (numpy only).

Two methods over the shortlists of consecutive queries (``docs/sequences.md``):

- :func:`forward_filter` (``"hmm"``): a hidden Markov model whose states are the shortlisted
  database images; it works with any index, ordered or not, as it uses only their GPS.
- :func:`seqslam_scores` (``"seqslam"``): SeqSLAM-style matching along a recorded route order
  (database images with a sequence id and a position in it).

Shared by ``evpr evaluate --sequence``, the service's sessions and the client's tracks.
"""

from evpr.sequence.hmm import Posterior, forward_filter, transition_weights
from evpr.sequence.observation import Observation
from evpr.sequence.params import METHODS, SequenceParams
from evpr.sequence.seqslam import seqslam_scores
from evpr.sequence.track import rank_last

__all__ = [
    "METHODS",
    "Observation",
    "Posterior",
    "SequenceParams",
    "forward_filter",
    "rank_last",
    "seqslam_scores",
    "transition_weights",
]
