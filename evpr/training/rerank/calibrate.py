"""The re-ranker stage's last step: fit the calibrators of ``p_correct`` on val.

After the epoch is chosen, the kept network ranks the val queries of every traverse once more,
against the daytime val images and against the **daytime train and val images together** (the
map a robot would hold around the val stretch; the val database alone, 30-40 places, makes too
few look-alike errors to learn from, and two sizes teach the calibrator what a larger map
does), with the classifier's logits and the edge check's costs of every shortlisted candidate,
and :func:`evpr.confidence.fitting.fit_calibration` fits the single-burst calibrators
(retrieval order and the served re-ranking, at its depth and weights) and the sequence ones,
with the fix thresholds for the target precision. Off the map, the val images of the query's
half of the stretch leave the database. The export writes the calibrators into
``model.json`` (docs/confidence.md). Nothing of the test split is used.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from evpr.confidence.calibrator import TARGET_PRECISION
from evpr.confidence.fitting import Database, Policy, RankedSplit, fit_calibration
from evpr.events.edges import shortlist_edge_costs
from evpr.scoring import candidate_sq_distances
from evpr.training.data import InputStore, latlon
from evpr.training.recall import rank_by_distance
from evpr.training.rerank.evaluate import ValSet, head_features, shortlist_logits
from evpr.training.rerank.features import FeatureCache

log = logging.getLogger(__name__)

#: Shortlist length of every calibration query (the service's sequence depth).
SHORTLIST = 30


def _database(train_db: FeatureCache, val_db: FeatureCache) -> Database:
    """The train and val images of the database traverse (rows: train's, then val's)."""
    samples = [*train_db.samples, *val_db.samples]
    in_val = np.r_[np.zeros(len(train_db), bool), np.ones(len(val_db), bool)]
    pos = np.array([s.index for s in samples], dtype=np.float64)
    return Database.around_stretch(latlon(samples), pos, in_val)


@torch.no_grad()
def calibration_splits(
    heads: tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module],
    val: ValSet,
    train_db: FeatureCache,
    edge_maps: tuple[InputStore, str, str] | None,
    device: torch.device,
) -> tuple[list[RankedSplit], Database]:
    """Per traverse: its val queries ranked against the train + val images, with every
    candidate's logit and, with ``edge_maps`` = ``(store, query modality, database
    modality)`` (an event-to-image model), its edge cost."""
    q_head, d_head, reranker = heads
    db = _database(train_db, val.db)
    desc = np.concatenate([train_db.desc, val.db.desc])
    d_cls = torch.cat(
        [head_features(d_head, train_db, device), head_features(d_head, val.db, device)]
    )
    q_cls = head_features(q_head, val.queries, device)
    db_edges = q_edges = None
    if edge_maps is not None:
        store, qmod, dmod = edge_maps
        db_edges = store.edges([*train_db.samples, *val.db.samples], dmod)
        q_edges = store.edges(val.queries.samples, qmod)
    out = []
    for rows in val.rows.values():
        qs = [val.queries.samples[i] for i in rows]
        q_desc = val.queries.desc[rows]
        ranked = rank_by_distance(q_desc, desc, SHORTLIST)
        q = q_cls[torch.from_numpy(rows).to(device)]
        edge = None
        if db_edges is not None:
            edge = shortlist_edge_costs(q_edges[rows], db_edges, ranked, store.edge_config)
        out.append(
            RankedSplit(
                query_latlon=latlon(qs),
                query_t_s=np.array([s.t_us / 1e6 for s in qs]),
                ranked=ranked,
                sq_dist=candidate_sq_distances(q_desc, desc, ranked).astype(np.float64),
                logits=shortlist_logits(reranker, q, d_cls, ranked).astype(np.float64),
                edge=None if edge is None else edge.astype(np.float64),
            )
        )
    return out, db


@torch.no_grad()
def val_only_splits(
    heads: tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module],
    val: ValSet,
    device: torch.device,
) -> tuple[list[RankedSplit], Database]:
    """Per traverse: the val ranking against the val images alone (the stage's own), with
    the classifier's logits of every candidate."""
    q_head, d_head, reranker = heads
    q_cls = head_features(q_head, val.queries, device)
    d_cls = head_features(d_head, val.db, device)
    out = []
    for t, rows in val.rows.items():
        qs = [val.queries.samples[i] for i in rows]
        q = q_cls[torch.from_numpy(rows).to(device)]
        out.append(
            RankedSplit(
                query_latlon=latlon(qs),
                query_t_s=np.array([s.t_us / 1e6 for s in qs]),
                ranked=val.ranked[t],
                sq_dist=val.sq_dist[t].astype(np.float64),
                logits=shortlist_logits(reranker, q, d_cls, val.ranked[t]).astype(np.float64),
                edge=None if val.edge is None else val.edge[t].astype(np.float64),
            )
        )
    pos = np.array([s.index for s in val.db.samples], dtype=np.float64)
    return out, Database.of_stretch(latlon(val.db.samples), pos)


def calibrate(
    heads: tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module],
    val: ValSet,
    train_db: FeatureCache,
    edge_maps: tuple[InputStore, str, str] | None,
    device: torch.device,
    metrics: dict[str, Any],
    target_precision: float = TARGET_PRECISION,
) -> dict[str, Any]:
    """The ``calibration`` block for the checkpoint's ``metrics`` (its chosen depth, fused
    weight and edge weight: ``best_rerank_k``, ``rerank_distance_weight``,
    ``rerank_edge_weight``)."""
    policy = Policy(
        depth=int(metrics.get("best_rerank_k") or 10),
        distance_weight=float(metrics.get("rerank_distance_weight") or 0.0),
        edge_weight=float(metrics.get("rerank_edge_weight") or 0.0),
    )
    small = val_only_splits(heads, val, device)
    large = calibration_splits(heads, val, train_db, edge_maps, device)
    where = (
        f"val: {sum(len(s.ranked) for s in small[0])} queries of {len(small[0])} traverses "
        f"against the {small[1].size()} daytime val images and against {large[1].size()} "
        "daytime train and val images, and off the map without their half of the val stretch"
    )
    cal = fit_calibration([small, large], policy, where, target_precision)
    thresholds = {k: round(cal[k]["threshold"], 3) for k in ("retrieval", "rerank") if k in cal}
    log.info(
        "calibration on val: fix thresholds %s (target precision %g)%s", thresholds,
        target_precision, f"; skipped {cal['skipped']}" if "skipped" in cal else "",
    )  # fmt: skip
    return cal
