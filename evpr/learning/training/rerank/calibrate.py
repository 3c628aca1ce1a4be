"""The re-ranker stage's last step: fit the calibrators of ``p_correct`` on val.

After the epoch is chosen, the kept network ranks the val queries of every traverse once more,
against the daytime val images alone and with a quarter, a half and all of the **daytime train
images** (maps around the val stretch of several sizes: the val database alone, 30-40 places,
makes too few look-alike errors to learn from, and the served map may be smaller or larger),
with the classifier's logits and the edge check's costs of every shortlisted candidate,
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

from evpr.confidence.calibrator import OFF_MAP_BUDGET, TARGET_PRECISION
from evpr.confidence.fitting import fit_calibration
from evpr.confidence.ranked import RANKED_DEPTH, Database, Policy, RankedSplit
from evpr.core.geo import latlon_of
from evpr.core.recall import rank_by_distance
from evpr.core.scoring import candidate_sq_distances
from evpr.events.edges import shortlist_edge_costs
from evpr.learning.training.data import InputStore
from evpr.learning.training.rerank.evaluate import ValSet, head_features, shortlist_logits
from evpr.learning.training.rerank.features import FeatureCache

log = logging.getLogger(__name__)


#: Shares of the train images added to the val images: databases of several sizes, so the
#: calibrator meets maps smaller and larger than the one it will serve (a larger map holds
#: more look-alikes).
TRAIN_SHARES = (0.0, 0.25, 0.5, 1.0)


def _database(train_db: FeatureCache, keep: np.ndarray, val_db: FeatureCache) -> Database:
    """The train images ``keep`` and the val images of the database traverse (rows: those
    train images, then val's)."""
    samples = [train_db.samples[i] for i in keep] + list(val_db.samples)
    in_val = np.r_[np.zeros(len(keep), bool), np.ones(len(val_db), bool)]
    pos = np.array([s.index for s in samples], dtype=np.float64)
    return Database.around_stretch(latlon_of(samples), pos, in_val)


@torch.no_grad()
def calibration_maps(
    heads: tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module],
    val: ValSet,
    train_db: FeatureCache,
    edge_maps: tuple[InputStore, str, str] | None,
    device: torch.device,
    shares: tuple[float, ...] = TRAIN_SHARES,
    seed: int = 0,
) -> list[tuple[list[RankedSplit], Database]]:
    """Per database (the val images with each share of the train images, drawn at random):
    per traverse, its val queries ranked against it, with every candidate's logit and, with
    ``edge_maps`` = ``(store, query modality, database modality)`` (an event-to-image model),
    its edge cost."""
    q_head, d_head, reranker = heads
    d_cls_all = torch.cat(
        [head_features(d_head, train_db, device), head_features(d_head, val.db, device)]
    )
    desc_all = np.concatenate([train_db.desc, val.db.desc])
    q_cls = head_features(q_head, val.queries, device)
    db_edges_all = q_edges = None
    if edge_maps is not None:
        store, qmod, dmod = edge_maps
        db_edges_all = store.edges([*train_db.samples, *val.db.samples], dmod)
        q_edges = store.edges(val.queries.samples, qmod)
    rng = np.random.default_rng(seed)
    n_train = len(train_db)
    out = []
    for share in shares:
        keep = np.sort(rng.permutation(n_train)[: int(round(share * n_train))])
        rows_all = np.r_[keep, n_train + np.arange(len(val.db))]
        desc, d_cls = desc_all[rows_all], d_cls_all[torch.from_numpy(rows_all).to(device)]
        db_edges = None if db_edges_all is None else db_edges_all[rows_all]
        splits = []
        for rows in val.rows.values():
            qs = [val.queries.samples[i] for i in rows]
            q_desc = val.queries.desc[rows]
            ranked = rank_by_distance(q_desc, desc, RANKED_DEPTH)
            q = q_cls[torch.from_numpy(rows).to(device)]
            edge = None
            if db_edges is not None:
                edge = shortlist_edge_costs(q_edges[rows], db_edges, ranked, store.edge_config)
            splits.append(
                RankedSplit.of_shortlists(
                    qs,
                    ranked,
                    candidate_sq_distances(q_desc, desc, ranked),
                    shortlist_logits(reranker, q, d_cls, ranked),
                    edge,
                )
            )
        out.append((splits, _database(train_db, keep, val.db)))
    return out


def calibrate(
    heads: tuple[torch.nn.Module, torch.nn.Module, torch.nn.Module],
    val: ValSet,
    train_db: FeatureCache,
    edge_maps: tuple[InputStore, str, str] | None,
    device: torch.device,
    metrics: dict[str, Any],
    target_precision: float = TARGET_PRECISION,
    off_map_budget: float | None = OFF_MAP_BUDGET,
) -> dict[str, Any]:
    """The ``calibration`` block for the checkpoint's ``metrics`` (its chosen depth, fused
    weight and edge weight: ``best_rerank_k``, ``rerank_distance_weight``,
    ``rerank_edge_weight``), the sequence thresholds held to ``off_map_budget``."""
    policy = Policy(
        depth=int(metrics.get("best_rerank_k") or 10),
        distance_weight=float(metrics.get("rerank_distance_weight") or 0.0),
        edge_weight=float(metrics.get("rerank_edge_weight") or 0.0),
    )
    maps = calibration_maps(heads, val, train_db, edge_maps, device)
    sizes = ", ".join(str(db.size()) for _, db in maps)
    where = (
        f"val: {sum(len(s.ranked) for s in maps[0][0])} queries of {len(maps[0][0])} traverses "
        f"against databases of {sizes} daytime images (the val ones, and a share of the "
        "train ones), and off the map without their half of the val stretch"
    )
    cal = fit_calibration(maps, policy, where, target_precision, off_map_budget=off_map_budget)
    thresholds = {k: round(cal[k]["threshold"], 3) for k in ("retrieval", "rerank") if k in cal}
    log.info(
        "calibration on val: fix thresholds %s (target precision %g)%s", thresholds,
        target_precision, f"; skipped {cal['skipped']}" if "skipped" in cal else "",
    )  # fmt: skip
    return cal
