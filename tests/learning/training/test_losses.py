"""L = L_triplet + L_cls, and the InfoNCE option."""

from __future__ import annotations

import math

import pytest
import torch

from evpr.learning.training.losses import (
    MARGIN,
    classification_loss,
    contrastive_loss,
    triplet_loss,
)


def test_triplet_loss_averages_violating_pairs():
    a = torch.tensor([[0.0, 0.0]])
    p = torch.tensor([[1.0, 0.0]])  # d(a,p) = 1
    cands = torch.tensor([[1.0, 0.0], [0.0, 1.05], [0.0, 0.5], [3.0, 0.0]])
    mask = torch.tensor([[False, True, True, True]])
    loss, stats = triplet_loss(a, p, cands, mask, margin=0.1)
    # violating: d=1.05 (hinge 0.05) and d=0.5 (hinge 0.6); d=3 is not; cands[0] is masked
    assert loss.item() == pytest.approx((0.05 + 0.6) / 2, abs=1e-6)
    assert stats["violating"] == pytest.approx(2 / 3)
    assert MARGIN == 0.1  # the paper's alpha


def test_triplet_loss_zero_without_violation_and_differentiable():
    a = torch.zeros(1, 2, requires_grad=True)
    loss, _ = triplet_loss(a, torch.zeros(1, 2), torch.tensor([[5.0, 0]]), torch.tensor([[True]]))
    assert loss.item() == 0.0
    loss.backward()
    assert a.grad is not None


def test_classification_loss():
    s_ap = torch.tensor([0.0])
    s_an = torch.tensor([[0.0, 0.0]])
    assert classification_loss(s_ap, s_an).item() == pytest.approx(2 * math.log(2))
    good = classification_loss(torch.tensor([10.0]), torch.tensor([[-10.0]]))
    assert good.item() < 1e-3


def test_contrastive_loss_is_log_of_candidates_at_zero_similarity():
    # orthogonal unit vectors: every logit 0, the loss log(1 + #negatives); masked ones left out
    a = torch.tensor([[1.0, 0.0, 0.0]])
    p = torch.tensor([[0.0, 1.0, 0.0]])
    cands = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    mask = torch.tensor([[False, True, True, False]])
    loss = contrastive_loss(a, p, cands, mask, temperature=0.1)
    assert loss.item() == pytest.approx(math.log(3), abs=1e-6)


@pytest.mark.parametrize("temperature", [0.05, 0.1, 0.5])
def test_contrastive_loss_falls_as_the_positive_nears_and_pulls_it(temperature):
    torch.manual_seed(0)
    cands = torch.nn.functional.normalize(torch.randn(6, 8), dim=1)
    mask = torch.ones(1, 6, dtype=torch.bool)
    a = torch.nn.functional.normalize(torch.randn(1, 8), dim=1)
    far = torch.nn.functional.normalize(-a + 0.1 * torch.randn(1, 8), dim=1)
    near = torch.nn.functional.normalize(a + 0.1 * torch.randn(1, 8), dim=1)
    assert contrastive_loss(a, near, cands, mask, temperature) < contrastive_loss(
        a, far, cands, mask, temperature
    )
    pos = far.clone().requires_grad_(True)
    contrastive_loss(a, pos, cands, mask, temperature).backward()
    assert (pos.grad * a).sum() < 0  # a descent step moves the positive towards the anchor


def test_contrastive_loss_of_an_anchor_without_negatives_is_zero():
    a = torch.tensor([[1.0, 0.0]])
    loss = contrastive_loss(a, a, torch.tensor([[0.0, 1.0]]), torch.tensor([[False]]), 0.1)
    assert loss.item() == pytest.approx(0.0, abs=1e-6)
