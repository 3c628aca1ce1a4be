"""The temporal-window ensemble and sequence-matching rows of ``evpr evaluate``.

The numpy side (costs, rankings, keys and labels) is :mod:`evpr.learning.evaluation.sequences`; this
module embeds the windows and scores the re-ranker's logits with the checkpoint.
"""

from __future__ import annotations

import numpy as np

from evpr.core.errors import EvprError
from evpr.learning.evaluation import methods, protocol
from evpr.learning.evaluation import sequences as seq
from evpr.learning.evaluation.choice import served_choice
from evpr.learning.evaluation.runner import Runner
from evpr.learning.evaluation.splits import Split, score


def resolve_costs(ckpt: dict, lengths, costs: str) -> tuple[str, float, float]:
    """``(costs, distance weight, edge weight)`` the sequence rows match on: ``auto`` is fused
    where the checkpoint's val choice re-ranks with a fused weight (as the service does by
    default), else distance; ``fused`` needs such a weight."""
    served = served_choice(ckpt) or {}
    weight = float(served.get("distance_weight") or 0.0)
    if not lengths:  # a window ensemble alone: no sequence rows, nothing to cost
        costs = "distance"
    elif costs == "auto":
        costs = "fused" if served.get("helps") and weight > 0 else "distance"
    if costs == "fused" and not weight > 0:
        raise EvprError(
            "fused sequence costs need a checkpoint whose re-ranker stage chose a fused weight "
            "> 0 (model metrics rerank_distance_weight); use --sequence-costs distance"
        )
    return costs, weight, float(served.get("edge_weight") or 0.0)


def sequence_rows(
    runner: Runner,
    model,
    ckpt: dict,
    sp: Split,
    db: methods.Embeddings,
    qs: dict,
    retrieved: dict[str, np.ndarray],
    lengths,
    windows_ms,
    method: str,
    costs: str = "distance",
) -> tuple[dict[str, dict], dict]:
    """The window-ensemble and sequence rows: ``({key: method}, info)``.

    ``costs``: ``distance`` (squared descriptor distances), ``fused`` (with the re-ranker's
    logits over the whole shortlist and the checkpoint's fused weight, as the service's
    sessions do when they re-rank), or ``auto`` (:func:`resolve_costs`)."""
    from evpr.sequence import SequenceParams

    method = "seqslam" if method == "auto" else method  # the database is an ordered traverse
    params = SequenceParams()
    costs, weight, edge_weight = resolve_costs(ckpt, lengths, costs)
    rows: dict[str, dict] = {}
    q_retr = {t: q.retr for t, q in qs.items()}
    q_cls = {t: [q.cls] for t, q in qs.items()}
    spread = None
    if windows_ms:
        by_window = runner.embed_windows(model, ckpt, sp, windows_ms)
        q_cls = {t: [e.cls for e in v] for t, v in by_window.items()}
        fused = {t: seq.fused_queries([e.retr for e in v]) for t, v in by_window.items()}
        q_retr = {t: f[0] for t, f in fused.items()}
        spread = {t: f[1] for t, f in fused.items()}
        depth = max(protocol.RECALL_NS)
        retrieved = {t: methods.retrieve(q, db.retr, depth) for t, q in q_retr.items()}
        rows["windows"] = {
            "label": f"Ours (retrieval, windows {'/'.join(f'{w:g}' for w in windows_ms)} ms)",
            **score(sp, retrieved),
        }
    short = {t: r[:, : seq.SEQUENCE_DEPTH] for t, r in retrieved.items()}
    logits = edge = None
    if costs == "fused":  # a window ensemble's logit is the mean of its windows' logits
        dev = runner.device
        logits = {
            t: np.mean([methods.rerank_scores(model, c, db.cls[r], dev) for c in q_cls[t]], axis=0)
            for t, r in short.items()
        }
        if edge_weight > 0:
            edge = runner.edge_costs(ckpt, sp, short, windows_ms)
    for length in lengths:
        ranked = seq.sequence_rankings(
            sp.queries, q_retr, short, sp.db, db.retr, int(length), method, params, spread,
            logits, weight, edge, edge_weight,
        )  # fmt: skip
        rows[seq.method_key(length, windows_ms, costs)] = {
            "label": seq.method_label(length, method, windows_ms, costs),
            "length": int(length),
            **score(sp, ranked),
        }
    return rows, _info(method, lengths, windows_ms, costs, weight, edge_weight, params)


def _info(method, lengths, windows_ms, costs, weight, edge_weight, params) -> dict:
    """The results' ``sequence`` block: how the rows were made."""
    return {
        "method": method,
        "lengths": [int(v) for v in lengths],
        "windows_ms": [float(w) for w in windows_ms] if windows_ms else None,
        "depth": seq.SEQUENCE_DEPTH,
        "costs": costs,
        "distance_weight": weight if costs == "fused" else None,
        "edge_weight": edge_weight if costs == "fused" else None,
        "params": params.to_dict(),
        "how": "each traverse's queries in time order; query n ranked over queries n-L+1..n",
    }
