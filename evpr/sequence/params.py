"""Parameters of sequence matching (one frozen dataclass; every number documented)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from evpr.core.errors import EvprError

#: Sequence-matching methods: ``hmm`` (any index) and ``seqslam`` (an index with a route order).
METHODS = ("hmm", "seqslam")


@dataclass(frozen=True)
class SequenceParams:
    """How consecutive queries are combined.

    Attributes:
        max_speed_mps: the fastest the robot moves, m/s. Between two queries ``dt`` seconds
            apart, a candidate reachable within ``max_speed_mps * dt`` of a previous one keeps
            all of its belief (default 30 m/s = 108 km/h, above a car in a city).
        position_sigma_m: metres of slack beyond that reach, a Gaussian fall-off: GPS noise of
            the database and the spacing of its images (default 10 m, the demo route's
            spacing; Brisbane-Event-VPR's images are ~1-10 m apart).
        temperature: emission ``exp(-(c - c_min) / temperature)`` over a query's candidate
            costs ``c`` (squared descriptor distances, 0..4 for unit descriptors, or the fused
            costs ``distance - logit / w``, in the same units). Lower trusts
            single queries more. Default 0.05, chosen on the demo route's val split
            (``docs/sequences.md``).
        jump_probability: the prediction any candidate gets whatever came before it, relative
            to one that all the previous belief reaches (default 1e-3): the filter can
            re-localise after a wrong start or a kidnapping, but one outlier query does not
            move it beyond the maximum speed.
        seqslam_max_step: SeqSLAM: the largest route positions moved per query, both directions
            (default 3).
        seqslam_steps: SeqSLAM: velocities tried between ``-max`` and ``+max`` (default 13).
    """

    max_speed_mps: float = 30.0
    position_sigma_m: float = 10.0
    temperature: float = 0.05
    jump_probability: float = 1e-3
    seqslam_max_step: float = 3.0
    seqslam_steps: int = 13

    def __post_init__(self) -> None:
        positive = ("max_speed_mps", "position_sigma_m", "temperature", "seqslam_max_step")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise EvprError(f"sequence parameter {name} must be a positive number, got {v!r}")
        jp = self.jump_probability
        if not (isinstance(jp, (int, float)) and 0 <= jp < 1):
            raise EvprError(f"sequence parameter jump_probability must be in [0, 1), got {jp!r}")
        if not (isinstance(self.seqslam_steps, int) and self.seqslam_steps >= 1):
            raise EvprError(
                f"sequence parameter seqslam_steps must be an integer >= 1, "
                f"got {self.seqslam_steps!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> SequenceParams:
        """From a dict with any subset of the fields; unknown keys are an error."""
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise EvprError(
                f"unknown sequence parameter(s) {', '.join(unknown)} (known: "
                f"{', '.join(sorted(known))})"
            )
        return cls(**d)
