"""``evpr train --max-steps 0`` with ``rerank_epochs=0``: the initial network, validated and
saved untouched (the zero-shot checkpoint of a set of weights on a new dataset)."""

import pytest
import torch

from evpr.core.errors import EvprError
from evpr.learning.training.options import check_limits
from evpr.learning.training.rerank.config import RerankConfig


def test_zero_steps_and_epochs_are_allowed_negative_ones_are_not():
    check_limits(0, None, None)
    with pytest.raises(EvprError, match="max_steps must be an integer >= 0"):
        check_limits(-1, None, None)
    with pytest.raises(EvprError, match="threads must be an integer >= 1"):
        check_limits(None, None, 0)
    assert RerankConfig(epochs=0).epochs == 0
    with pytest.raises(EvprError, match="rerank epochs must be an integer >= 0"):
        RerankConfig(epochs=-1)


@pytest.mark.parametrize("bad", [-0.1, 1.0, "x", True])
def test_the_off_map_budget_is_a_share_or_none(bad):
    assert RerankConfig().off_map_budget == 0.01 and RerankConfig(off_map_budget=None)
    with pytest.raises(EvprError, match="off_map_budget must be a number in"):
        RerankConfig(off_map_budget=bad)


def test_zero_shot_checkpoint_holds_the_initial_weights(tiny_dataset, tiny_checkpoint, tmp_path):
    from evpr.learning.training.train import main as train_main

    best = train_main(
        dataset=tiny_dataset, out=tmp_path / "run", preset="tiny", max_steps=0, device="cpu",
        init=tiny_checkpoint, rerank_epochs=0, rerank_off_map_budget=0.05,
    )  # fmt: skip
    got = torch.load(best, weights_only=False)
    init = torch.load(tiny_checkpoint, weights_only=False)
    assert (tmp_path / "run" / "done.json").read_text().count('"steps": 0') == 1
    branches = [k for k in init["state_dict"] if k.split(".")[0].endswith("_branch")]
    assert branches
    for k in branches:  # the retrieval network is the initial one, untouched
        assert torch.equal(got["state_dict"][k], init["state_dict"][k]), k
    assert "calibration" in got["metrics"]  # validated, chosen on val and calibrated
    assert got["metrics"]["calibration"]["off_map_budget"] == 0.05  # the stage's option
