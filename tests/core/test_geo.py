"""evpr.core.geo: the positions of samples, the one helper every stage uses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from evpr.core.geo import distance_m, latlon_of


@dataclass
class _At:
    lat: float
    lon: float


@pytest.mark.parametrize("n", [0, 1, 3])
def test_latlon_of_is_float64_n_by_2(n: int) -> None:
    items = [_At(-27.47 + i * 1e-4, 153.02 - i * 1e-4) for i in range(n)]
    ll = latlon_of(items)
    assert ll.shape == (n, 2) and ll.dtype == np.float64
    if n:
        assert ll[-1].tolist() == [items[-1].lat, items[-1].lon]


def test_latlon_of_takes_any_iterable() -> None:
    ll = latlon_of(_At(0.0, lon) for lon in (0.0, 1e-3))
    assert distance_m(*ll[0], *ll[1]) == pytest.approx(111.2, abs=0.5)  # 1e-3 deg at the equator
