"""Hard-negative mining: random far-away candidates, or (``n_candidates = 0``) the whole pool."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.errors import EvprError
from evpr.learning.training.config import train_config
from evpr.learning.training.data import TripletSet
from evpr.learning.training.mining import DescriptorCache


def _cache(n_pool: int = 40, dim: int = 8, seed: int = 0) -> tuple[DescriptorCache, np.ndarray]:
    """One anchor whose pool holds ``n_pool`` images, the first 3 near it (not negatives)."""
    rng = np.random.default_rng(seed)
    far = np.ones(n_pool, bool)
    far[:3] = False
    triplets = TripletSet(
        anchors=[None], pools={"daytime": [None] * n_pool}, anchor_pool=["daytime"],
        positive=np.array([0]), far=[far],
    )  # fmt: skip
    cache = DescriptorCache(triplets, "rgb")
    cache.desc["daytime"] = rng.normal(size=(n_pool, dim)).astype(np.float32)
    return cache, rng.normal(size=(1, dim)).astype(np.float32)


@pytest.mark.parametrize("n_neg", [1, 2, 5])
def test_the_whole_pool_gives_the_nearest_far_images(n_neg):
    cache, anchor = _cache()
    got = cache.mine(np.array([0]), anchor, n_neg, 0, np.random.default_rng(1))[0]
    d = ((cache.desc["daytime"] - anchor) ** 2).sum(1)
    d[:3] = np.inf  # within the radius: never a negative
    assert list(got) == list(np.argsort(d, kind="stable")[:n_neg])


def test_random_candidates_are_far_and_no_harder_than_the_whole_pool():
    cache, anchor = _cache()
    d = ((cache.desc["daytime"] - anchor) ** 2).sum(1)
    hardest = cache.mine(np.array([0]), anchor, 2, 0, np.random.default_rng(1))[0]
    for seed in range(20):
        got = cache.mine(np.array([0]), anchor, 2, 10, np.random.default_rng(seed))[0]
        assert len(got) == 2 and (got >= 3).all()
        assert d[got].sum() >= d[hardest].sum()


def test_n_candidates_must_not_be_negative():
    assert train_config("lite", n_candidates=0).n_candidates == 0
    with pytest.raises(EvprError, match="n_candidates"):
        train_config("lite", n_candidates=-1)
