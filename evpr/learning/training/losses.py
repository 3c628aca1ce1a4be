"""The losses of Ji et al., Sec. III-D/E/F: ``L = L_triplet + L_cls``.

- ``L_triplet = max(d(a, p) - d(a, n) + alpha, 0)`` with Euclidean d on the retrieval
  descriptors and margin alpha = 0.1. Over many negatives it is averaged over the violating
  (a, n) pairs, as NetVLAD sums over its violating hard negatives; taking only the single hardest
  negative collapsed to the margin in a probe (issue 4).
- ``L_cls = BCE(S_ap, 1) + BCE(S_an, 0)`` on the re-ranker logits of anchor-positive and
  anchor-negative pairs (the negative term averaged over an anchor's negatives).

``contrastive_loss`` (InfoNCE over the same negatives) replaces ``L_triplet`` in the ``lite``
preset (``TrainConfig.retrieval_loss``; docs/training.md, "Loss").
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

MARGIN = 0.1  # paper, Sec. III-F


def triplet_loss(
    anchor: torch.Tensor,
    positive: torch.Tensor,
    candidates: torch.Tensor,
    neg_mask: torch.Tensor,
    margin: float = MARGIN,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Triplet loss over all valid negatives, averaged over the violating ones.

    Args:
        anchor: (B, D) anchor descriptors; positive: (B, D) their positives.
        candidates: (M, D) database-side descriptors of the batch (positives and negatives).
        neg_mask: bool (B, M), True where ``candidates[m]`` is a negative of anchor b.
        margin: alpha.

    Returns:
        (scalar loss, stats: fraction of violating pairs, mean d(a,p), mean d(a,n)).
    """
    d_ap = (anchor - positive).norm(dim=1)  # (B,)
    d_an = torch.cdist(anchor.float(), candidates.float())  # (B, M)
    hinge = F.relu(d_ap.float()[:, None] - d_an + margin) * neg_mask
    viol = (hinge > 0) & neg_mask
    n_viol = viol.sum()
    loss = hinge.sum() / n_viol.clamp(min=1)
    nm = neg_mask.sum().clamp(min=1)
    stats = {
        "violating": float(n_viol) / float(nm),
        "d_ap": float(d_ap.detach().mean()),
        "d_an": float((d_an.detach() * neg_mask).sum() / nm),
    }
    return loss, stats


def classification_loss(s_ap: torch.Tensor, s_an: torch.Tensor) -> torch.Tensor:
    """``BCE(S_ap, 1) + BCE(S_an, 0)``.

    Args:
        s_ap: (B,) logits of anchor-positive pairs.
        s_an: (B, N) logits of anchor-negative pairs (averaged over N, then over B).
    """
    s_ap, s_an = s_ap.float(), s_an.float()
    pos = F.binary_cross_entropy_with_logits(s_ap, torch.ones_like(s_ap))
    neg = F.binary_cross_entropy_with_logits(s_an, torch.zeros_like(s_an))
    return pos + neg


def contrastive_loss(
    anchor: torch.Tensor,
    positive: torch.Tensor,
    candidates: torch.Tensor,
    neg_mask: torch.Tensor,
    temperature: float,
) -> torch.Tensor:
    """In-batch InfoNCE over the same negatives as :func:`triplet_loss` (an option, not the
    paper's loss): per anchor ``-log softmax`` of its positive among itself and its negatives,
    on cosine similarities over ``temperature``.

    Args:
        anchor: (B, D) L2-normalised anchor descriptors; positive: (B, D) their positives.
        candidates: (M, D) database-side descriptors of the batch.
        neg_mask: bool (B, M), True where ``candidates[m]`` is a negative of anchor b; the
            other candidates (the anchor's own positive among them) are left out.
        temperature: tau > 0; cosine 1 apart is ``1 / tau`` in logits.

    Returns:
        the scalar loss, averaged over the anchors.
    """
    s_ap = (anchor * positive).sum(dim=1, keepdim=True)  # (B, 1)
    s_an = anchor @ candidates.T  # (B, M)
    s_an = s_an.masked_fill(~neg_mask, float("-inf"))
    logits = torch.cat([s_ap, s_an], dim=1).float() / temperature
    return -(logits[:, 0] - torch.logsumexp(logits, dim=1)).mean()
