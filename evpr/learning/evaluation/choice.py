"""How the cross-modal rows re-rank: each a :class:`Reordering` of the retrieval shortlist.

- ``hybrid``: the paper's classifier order over the top K (Ji et al., Sec. III-F), K given or
  chosen on val (:func:`choose_on_val`);
- ``fused``: the fused score ``logit - w * d`` (:mod:`evpr.core.scoring`), depth and weight chosen
  on val or read from the checkpoint;
- ``fused_edges``: the fused score with the edge check's cost;
- ``served``: what ``POST /localize`` does by default with this checkpoint's export (the depth
  and weights its re-ranker stage chose on val, ``model.json``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from evpr.core.scoring import RerankPolicy
from evpr.learning.evaluation import methods
from evpr.learning.evaluation.runner import Runner, edge_config
from evpr.learning.evaluation.splits import Split, score

log = logging.getLogger(__name__)

#: Re-ranking depths tried on val when ``rerank_k="auto"``.
K_CANDIDATES = (5, 10, 20, 30, 50, 100)
#: K used when ``rerank_k="auto"`` but the dataset has no val split to choose on.
FALLBACK_RERANK_K = 30


@dataclass(frozen=True)
class Reordering:
    """One re-ranked row: the method key and its :class:`~evpr.core.scoring.RerankPolicy`."""

    key: str
    policy: RerankPolicy


@dataclass
class RerankChoice:
    """The hybrid's K and the fused rows' parameters, with how they were chosen (JSON)."""

    k: int
    selection: dict
    fusion: dict | None
    fusion_edges: dict | None
    served: dict | None

    def reorderings(self) -> list[Reordering]:
        """The re-ranked rows, in table order."""
        out = [Reordering("hybrid", RerankPolicy(self.k))]
        if self.fusion is not None:
            policy = RerankPolicy(int(self.fusion["depth"]), self.fusion["distance_weight"])
            out.append(Reordering("fused", policy))
        if self.fusion_edges is not None:
            out.append(Reordering("fused_edges", RerankPolicy.from_dict(self.fusion_edges)))
        if self.served is not None:
            out.append(Reordering("served", RerankPolicy.from_dict(self.served)))
        return out

    def to_results(self) -> dict:
        """The results' keys of this choice."""
        out = {
            "rerank_k": self.k,
            "rerank_k_selection": self.selection,
            "fusion": self.fusion,
            "fusion_edges": self.fusion_edges,
        }
        if self.served is not None:
            out["served"] = self.served
        return out


def rerank_choice(
    runner: Runner, model, ckpt: dict, val: Split | None, rerank_k: int | str
) -> RerankChoice:
    """K and the fused rows: chosen on ``val`` (``rerank_k="auto"``; the fallback K without a
    val split), or ``rerank_k`` given with the checkpoint's weights."""
    served = served_choice(ckpt)
    if rerank_k != "auto":
        k = int(rerank_k)
        return RerankChoice(
            k, {"how": "given"}, model_fusion(ckpt, k), model_fusion(ckpt, k, edges=True), served
        )
    if val is None or not (val.db and val.queries):
        return RerankChoice(
            FALLBACK_RERANK_K, {"how": "no val split: fallback default"}, None, None, served
        )
    return choose_on_val(runner, model, ckpt, val, served)


def choose_on_val(runner: Runner, model, ckpt: dict, val: Split, served: dict | None):
    """The hybrid's depth K (classifier order), the fused score's (depth, weight) and the
    fused score with the edge check's (depth, weight, edge weight), each with the best mean
    Recall@1 over the val scenarios (:func:`evpr.core.scoring.choose_fusion`)."""
    from evpr.core.scoring import DISTANCE_WEIGHTS, EDGE_WEIGHTS, choose_fusion, reorder_top

    db, qs = runner.embed(model, ckpt, val, "val")
    cands = [k for k in K_CANDIDATES if k <= len(val.db)] or [len(val.db)]
    retrieved = {t: methods.retrieve(q.retr, db.retr, max(cands)) for t, q in qs.items()}
    logits = {
        t: methods.rerank_scores(model, qs[t].cls, db.cls[r], runner.device)
        for t, r in retrieved.items()
    }
    sq = {t: methods.squared_distances(qs[t], db, r) for t, r in retrieved.items()}
    edge = runner.edge_costs(ckpt, val, retrieved)

    def r1(k: int, w: float, e: float) -> float:
        ranked = {
            t: reorder_top(r, logits[t][:, :k], sq[t], w, edge[t], e) for t, r in retrieved.items()
        }
        res = score(val, ranked)["scenarios"]
        vals = [v["recall"]["1"] for v in res.values() if v["n_queries"]]
        return float(np.mean(vals)) if vals else -1.0

    pure = choose_fusion(r1, cands, (0.0,))
    fused = choose_fusion(r1, cands, DISTANCE_WEIGHTS)
    with_edges = choose_fusion(r1, cands, DISTANCE_WEIGHTS, edge_weights=EDGE_WEIGHTS)
    log.info("rerank K chosen on val: %d (mean Recall@1 %s)", pure["depth"], pure["table"]["0.0"])
    how = "chosen on val: best mean hybrid Recall@1 over scenarios"
    fusion = {
        "depth": fused["depth"],
        "distance_weight": fused["distance_weight"],
        "how": "depth and weight chosen on val: best mean Recall@1 over scenarios",
        "val_mean_recall_at_1": fused["table"],
    }
    fusion_edges = {
        "depth": with_edges["depth"],
        "distance_weight": with_edges["distance_weight"],
        "edge_weight": with_edges["edge_weight"],
        "edge_check": edge_config(ckpt).to_dict(),
        "how": "depth and weights chosen on val: best mean Recall@1 over scenarios",
        "val_mean_recall_at_1": with_edges.get("edge_table", {}),
    }
    selection = {"how": how, "val_mean_recall_at_1": pure["table"]["0.0"]}
    return RerankChoice(pure["depth"], selection, fusion, fusion_edges, served)


def served_choice(ckpt: dict) -> dict | None:
    """The re-ranking the service applies by default to this checkpoint's export: the depth and
    weights its re-ranker stage chose on val (``model.json``'s ``rerank_depth``,
    ``rerank_distance_weight`` and ``rerank_edge_weight``), or None for a checkpoint without
    that choice."""
    m = ckpt.get("metrics") or {}
    if not m.get("best_rerank_k"):
        return None
    return {
        "depth": int(m["best_rerank_k"]),
        "distance_weight": float(m.get("rerank_distance_weight") or 0.0),
        "edge_weight": float(m.get("rerank_edge_weight") or 0.0),
        "helps": m.get("rerank_helps"),
        "how": "the checkpoint's choice on val (model.json rerank_depth, "
        "rerank_distance_weight, rerank_edge_weight)",
    }


def model_fusion(ckpt: dict, k: int, edges: bool = False) -> dict | None:
    """The fused score the checkpoint's training chose on val (its weight, at depth ``k``; with
    ``edges``, and its edge weight), or None when it chose the classifier order (or, with
    ``edges``, no edge check)."""
    m = ckpt.get("metrics") or {}
    w = float(m.get("rerank_distance_weight") or 0.0)
    e = float(m.get("rerank_edge_weight") or 0.0)
    if not w or (edges and not e):
        return None
    out = {"depth": int(k), "distance_weight": w, "how": "weights from the checkpoint"}
    if edges:
        out["edge_weight"] = e
    return out
