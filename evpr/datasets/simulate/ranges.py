"""A randomisation knob's range: what :mod:`.randomise` and :mod:`.scene` draw from."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evpr.core.errors import DatasetError


@dataclass(frozen=True)
class Range:
    """A knob's range, ``low <= v <= high``: drawn uniformly, or log-uniformly (``log``),
    rounded to an integer (``integer``)."""

    low: float
    high: float
    log: bool = False
    integer: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low <= self.high):
            raise DatasetError(f"a knob's range must be finite with low <= high: {self}")
        if self.log and self.low <= 0:
            raise DatasetError(f"a log-uniform knob needs low > 0: {self}")

    def draw(self, rng: np.random.Generator) -> float:
        if self.log:
            v = math.exp(rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            v = rng.uniform(self.low, self.high)
        v = min(max(v, self.low), self.high)
        return float(round(v)) if self.integer else float(v)
