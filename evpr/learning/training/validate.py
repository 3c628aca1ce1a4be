"""Validation during training: Recall@N of retrieval and of re-ranked retrieval (hybrid).

Database = the split's images of the database traverse; queries = the split of every traverse
(Ji et al., Sec. IV-B, on val instead of test). The hybrid method re-ranks the top
``rerank_k`` retrieved by the classifier logits (Sec. III-G, "Inference").
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from evpr.core.geo import latlon_of
from evpr.core.recall import DEFAULT_NS, rank_by_distance, recall_at_n, rerank
from evpr.learning.training.data import EvalSplit, InputStore
from evpr.learning.training.mining import embed

#: Re-ranking depths compared on val (as ``evpr evaluate --rerank-k auto`` compares them).
RERANK_KS = (5, 10, 20, 30)


@torch.no_grad()
def rerank_logits(
    model, q_cls: np.ndarray, c_cls: np.ndarray, device: torch.device, batch_size: int = 64
) -> np.ndarray:
    """``model.reranker(q (Q,F), c (Q,K,F)) -> (Q,K)`` in batches, numpy in and out."""
    was = model.reranker.training
    model.reranker.eval()
    out = []
    for i in range(0, len(q_cls), batch_size):
        q = torch.from_numpy(q_cls[i : i + batch_size]).to(device)
        c = torch.from_numpy(c_cls[i : i + batch_size]).to(device)
        out.append(model.reranker(q, c).float().cpu().numpy())
    model.reranker.train(was)
    return np.concatenate(out) if out else np.zeros(c_cls.shape[:2], np.float32)


def validate(
    model,
    store: InputStore,
    split: EvalSplit,
    query_modality: str,
    database_modality: str,
    device: torch.device,
    rerank_k: int = 10,
    batch_size: int = 64,
    amp: bool = False,
    ns: tuple[int, ...] = DEFAULT_NS,
    classifier_trained: bool = True,
) -> dict[str, Any]:
    """Recall@N per query traverse, and their means.

    Returns:
        ``{"retrieval": {traverse: recall_at_n result}, "hybrid": {...}, "mean_r1",
        "mean_hybrid_r1", "chance" (mean over traverses), "rerank_k", "hybrid_r1_by_k" (mean
        hybrid Recall@1 for each depth in ``RERANK_KS``), "best_rerank_k" (the best of them,
        recorded in model.json by the export as the service's default depth), "rerank_gain"
        (hybrid Recall@1 at that depth minus retrieval Recall@1) and "rerank_helps" (gain > 0:
        whether the service re-ranks by default)}``; recall keys are strings (JSON).

    ``classifier_trained=False`` (a retrieval stage with ``cls_weight=0``, whose classifier is
    still at its initialisation): the hybrid is scored all the same, but ``rerank_helps`` is
    False whatever its val gain, so that an export of the checkpoint does not re-rank by
    default on the strength of an untrained classifier's noise.
    """
    db_retr, db_cls = embed(
        model.image_branch, store, split.database, database_modality, device, batch_size, amp
    )
    db_ll = latlon_of(split.database)
    res: dict[str, Any] = {"retrieval": {}, "hybrid": {}, "rerank_k": int(rerank_k)}
    ks = sorted({k for k in RERANK_KS if k <= len(split.database)} | {int(rerank_k)})
    r1_by_k: dict[int, list[float]] = {k: [] for k in ks}
    for t, qs in split.queries.items():
        q_retr, q_cls = embed(
            model.event_branch, store, qs, query_modality, device, batch_size, amp
        )
        q_ll = latlon_of(qs)
        ranked = rank_by_distance(q_retr, db_retr, max(max(ns), *ks))
        kmax = min(max(ks), ranked.shape[1])
        all_scores = rerank_logits(model, q_cls, db_cls[ranked[:, :kmax]], device, batch_size)
        for kk in ks:  # hybrid Recall@1 per re-ranking depth (the service's default is chosen)
            if len(qs):
                rk = rerank(ranked, all_scores[:, : min(kk, kmax)])
                r1_by_k[kk].append(recall_at_n(rk, q_ll, db_ll, (1,))["recall"][1])
        scores = all_scores[:, : min(rerank_k, kmax)]
        for name, rk in (("retrieval", ranked), ("hybrid", rerank(ranked, scores))):
            r = recall_at_n(rk, q_ll, db_ll, ns)
            r["recall"] = {str(n): v for n, v in r["recall"].items()}
            # hubness diagnostic: distinct top-1 answers per query (1/Q: every query gets one)
            r["top1_distinct"] = float(len(np.unique(rk[:, 0])) / max(1, len(rk)))
            res[name][t] = r

    def mean(name: str, key: str = "1") -> float:
        v = [r["recall"][key] for r in res[name].values() if r["n_queries"]]
        return float(np.mean(v)) if v else float("nan")

    res["mean_r1"] = mean("retrieval")
    res["mean_hybrid_r1"] = mean("hybrid")
    ch = [r["chance"] for r in res["retrieval"].values() if r["n_queries"]]
    res["chance"] = float(np.mean(ch)) if ch else float("nan")
    res["top1_distinct"] = float(np.mean([r["top1_distinct"] for r in res["retrieval"].values()]))
    by_k = {str(k): float(np.mean(v)) for k, v in r1_by_k.items() if v}
    res["hybrid_r1_by_k"] = by_k
    # the depth with the best mean hybrid Recall@1 (ties: the shallower, cheaper one)
    res["best_rerank_k"] = int(min(by_k, key=lambda k: (-by_k[k], int(k)))) if by_k else None
    # re-ranking is worth its cost only if it beats the retrieval order it re-orders (an
    # under-trained classifier lowers Recall@1; the service then returns the FAISS order)
    gain = by_k[str(res["best_rerank_k"])] - res["mean_r1"] if by_k else float("nan")
    res["rerank_gain"] = float(gain)
    res["rerank_helps"] = bool(gain > 0 and classifier_trained) if by_k else None
    res["classifier_trained"] = bool(classifier_trained)
    return res
