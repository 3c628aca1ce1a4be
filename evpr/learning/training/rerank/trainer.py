"""The re-ranker stage's trainer (:mod:`evpr.learning.training.rerank.stage` runs it).

:class:`RerankStage` freezes the retrieval network, caches the classification heads' inputs of
the train and val splits (:mod:`.features`), mines the train shortlists (:mod:`.shortlists`),
and trains the heads and the MLP with BCE over them; it validates on val (:mod:`.evaluate`)
and fits the calibrators of ``p_correct`` (:mod:`.calibrate`).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from evpr.core.errors import EvprError
from evpr.core.geo import latlon_of
from evpr.core.scoring import DISTANCE_WEIGHTS, candidate_sq_distances
from evpr.datasets.format import Dataset
from evpr.learning.model.network import CrossModalNet, calibrate_batchnorm
from evpr.learning.training.data import InputStore
from evpr.learning.training.loop import warmup_cosine
from evpr.learning.training.rerank.calibrate import calibrate
from evpr.learning.training.rerank.config import RerankConfig
from evpr.learning.training.rerank.evaluate import ValSet, validate_rerank
from evpr.learning.training.rerank.features import FeatureCache, build_feature_cache
from evpr.learning.training.rerank.shortlists import Shortlists, mine_shortlists, near_far_auc
from evpr.learning.training.validate import RERANK_KS

#: the name its messages always had in ``train.log`` (the stage's)
log = logging.getLogger("evpr.learning.training.rerank.stage")


class RerankStage:
    """The stage's state: frozen network, caches, shortlists, optimiser and history."""

    def __init__(
        self,
        model: CrossModalNet,
        cfg: RerankConfig,
        store: InputStore,
        ds: Dataset,
        device: torch.device,
        database_traverse: str,
        out: Path,
        seed: int = 0,
        amp: bool = False,
    ):
        self.model, self.cfg, self.device, self.out = model, cfg, device, out
        self.store, self.amp = store, amp
        self.rng = np.random.default_rng(seed)
        self.pos_radius = cfg.radius_m if cfg.pos_radius_m is None else cfg.pos_radius_m
        model.requires_grad_(False).eval()
        self.q_head = model.event_branch.classification
        self.d_head = model.image_branch.classification
        self.opt = self._optimizer()
        # the caches draw their views from self.rng: train database, train queries, val
        self._build_train(ds, database_traverse)
        self._build_val(ds, database_traverse)
        self.epoch, self.step = 0, 0
        self.history: list[dict[str, Any]] = []
        self.best_key: list | None = None
        self.steps_per_epoch = math.ceil(len(self.short) / cfg.batch_size)

    def _optimizer(self) -> torch.optim.AdamW:
        """AdamW over the trainable heads and MLP (made trainable here), and the fused score's
        distance weight ``rho`` (its softplus; learnt when ``residual_weight`` is set)."""
        cfg = self.cfg
        trainable = {id(p): p for m in self._trainable() for p in m.parameters()}
        for p in trainable.values():
            p.requires_grad_(True)
        self.params = list(trainable.values())
        groups = [{"params": self.params, "weight_decay": cfg.weight_decay}]
        # the fused score's weight, learnt with the classifier (its softplus), when the loss
        # is on the fused score: the classifier then learns what the descriptor misses
        w0 = float(cfg.residual_weight or 0.0)
        self.rho = torch.tensor(math.log(math.expm1(w0)) if w0 else 0.0, device=self.device)
        if w0:
            self.rho.requires_grad_(True)
            groups.append({"params": [self.rho], "weight_decay": 0.0})
        return torch.optim.AdamW(groups, lr=cfg.lr)

    def _cache(self, branch: torch.nn.Module, samples: list, mod: str, views: int, name: str):
        """The heads' input features of ``samples`` (``views`` random crops each)."""
        cfg = self.cfg
        return build_feature_cache(
            branch, self.store, samples, mod, self.device, views, self.rng, cfg.min_crop,
            cfg.batch_embed, self.amp, int(cfg.max_memory_gib * 2**30), self.out, name,
        )  # fmt: skip

    def _build_train(self, ds: Dataset, database_traverse: str) -> None:
        """The train caches (database, queries; ``cfg.views`` each) and shortlists."""
        cfg, store, model = self.cfg, self.store, self.model
        qmod, dmod = model.config.query_modality, model.config.database_modality
        pool = store.load(ds.samples(database_traverse, "train"), dmod)
        queries = [s for t in ds.traverses for s in store.load(ds.samples(t, "train"), qmod)]
        if not pool or not queries:
            raise EvprError(f"{ds.root}: the train split has no database images or no queries")
        self.db = self._cache(model.image_branch, pool, dmod, cfg.views, "train database")
        self.q = self._cache(model.event_branch, queries, qmod, cfg.views, "train queries")
        exclude = None
        if qmod == dmod:  # one modality: a query never meets its own input
            pos = {(s.traverse, s.index): j for j, s in enumerate(pool)}
            exclude = np.array([pos.get((s.traverse, s.index), -1) for s in queries])
        self.short: Shortlists = mine_shortlists(
            self.q.desc, self.db.desc, latlon_of(queries), latlon_of(pool), cfg.shortlist_k,
            cfg.radius_m, exclude, cfg.pos_radius_m,
        )  # fmt: skip
        log.info(
            "re-ranker stage: %d train queries x %d candidates (%.1f positives each, %d forced), "
            "database %d images, %d views",
            len(self.short), self.short.cand.shape[1], float(self.short.label.sum(1).mean()),
            int(self.short.forced.sum()), len(pool), cfg.views,
        )  # fmt: skip

    def _build_val(self, ds: Dataset, database_traverse: str) -> None:
        """The val split's caches (one view) and edge maps: the choice of depth and weights."""
        store, model, vs = self.store, self.model, self.cfg.val_split
        qmod, dmod = model.config.query_modality, model.config.database_modality
        vdb = store.load(ds.samples(database_traverse, vs), dmod)
        vq = [s for t in ds.traverses for s in store.load(ds.samples(t, vs), qmod)]
        if not vdb or not vq:
            raise EvprError(f"{ds.root}: the {vs} split has no database images or no queries")
        vdb_cache = self._cache(model.image_branch, vdb, dmod, 1, "val database")
        vq_cache = self._cache(model.event_branch, vq, qmod, 1, "val queries")
        edges = None  # the edge check: events against images only (evpr.events.edges)
        if qmod == "event" and dmod in ("rgb", "aps"):
            edges = (store.edges(vq_cache.samples, qmod), store.edges(vdb_cache.samples, dmod))
        self.val = ValSet.build(vdb_cache, vq_cache, self.cfg.radius_m, edges, store.edge_config)

    def _trainable(self) -> list[torch.nn.Module]:
        heads = [self.q_head, self.d_head] if self.cfg.train_heads else []
        return [*heads, self.model.reranker.mlp]

    def close(self) -> None:
        for c in (self.db, self.q, self.val.db, self.val.queries):
            c.close()

    # --- one step ---------------------------------------------------------------------------
    def train_step(self, rows: np.ndarray, progress: float) -> float:
        """One BCE step over the shortlists (and random negatives) of queries ``rows``."""
        cfg, sh, dev = self.cfg, self.short, self.device
        cand, label, weight = sh.cand[rows], sh.label[rows], sh.weight[rows]
        if cfg.random_negatives:
            rnd = self.rng.integers(0, len(self.db), (len(rows), cfg.random_negatives))
            cand = np.concatenate([cand, rnd], axis=1)
            dm = np.take_along_axis(sh.dist_m[rows], rnd, axis=1)
            label = np.concatenate([label, dm <= cfg.radius_m], axis=1)  # by GPS, like the rest
            weight = np.concatenate([weight, (dm <= self.pos_radius) | (dm > cfg.radius_m)], 1)
        uniq, inv = np.unique(cand, return_inverse=True)
        for m in self._trainable():
            m.train()
        fq = self.q.get(rows, self.rng.integers(0, self.q.views, len(rows))).to(dev)
        fd = self.db.get(uniq, self.rng.integers(0, self.db.views, len(uniq))).to(dev)
        if cfg.feature_dropout:  # whole channels of the cached maps (dropout2d)
            fq = F.dropout2d(fq, cfg.feature_dropout)
            fd = F.dropout2d(fd, cfg.feature_dropout)
        q, d = self.q_head(fq), self.d_head(fd)
        logits = self.model.reranker(q, d[torch.from_numpy(inv.reshape(cand.shape)).to(dev)])
        if cfg.residual_weight:
            sq = candidate_sq_distances(self.q.desc[rows], self.db.desc, cand)
            logits = logits - F.softplus(self.rho) * torch.from_numpy(sq).to(dev)
        y = torch.from_numpy(label).to(dev)
        use = torch.from_numpy(weight).to(dev)
        bce = F.binary_cross_entropy_with_logits(logits.float(), y.float(), reduction="none")
        # the paper's BCE(S_ap, 1) + BCE(S_an, 0): positives and negatives weigh the same
        pos, neg = y & use, ~y
        loss = bce[pos].mean() + bce[neg].mean() if pos.any() else bce[neg].mean()
        if cfg.listwise_weight and pos.any():
            # per query: -log(softmax mass of its positives among its candidates)
            has = pos.any(dim=1)
            lg = logits.float()[has].masked_fill(~use[has], float("-inf"))
            top = lg.masked_fill(~pos[has], float("-inf")).logsumexp(dim=1)
            loss = loss + cfg.listwise_weight * (lg.logsumexp(dim=1) - top).mean()
        lr = warmup_cosine(cfg.lr, cfg.warmup_steps, cfg.final_lr, self.step, progress)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        return float(loss.detach())

    def run_epoch(self, progress) -> float:
        order = self.rng.permutation(len(self.short))
        bs = self.cfg.batch_size
        losses = []
        bar = tqdm(range(0, len(order), bs), desc=f"rerank epoch {self.epoch + 1}", leave=False)
        for i in bar:
            losses.append(self.train_step(order[i : i + bs], progress()))
            bar.set_postfix(loss=f"{losses[-1]:.3f}")
        self.epoch += 1
        return float(np.mean(losses))

    # --- validation -------------------------------------------------------------------------
    @torch.no_grad()
    def recalibrate(self) -> None:
        """Precise BatchNorm statistics of the heads over cached train maps (view 0)."""
        n, bs = self.cfg.calib_batches, self.cfg.batch_embed
        if not n:
            return
        for head, cache in ((self.q_head, self.q), (self.d_head, self.db)):
            rows = np.sort(np.random.default_rng(1234).permutation(len(cache))[: n * bs])
            calibrate_batchnorm(
                head, [cache.get(rows[i : i + bs]).to(self.device) for i in range(0, len(rows), bs)]
            )

    @torch.no_grad()
    def train_auc(self, max_queries: int = 512) -> float:
        """Near/far AUC of the classifier on (a fixed subset of) the train shortlists."""
        from evpr.learning.training.rerank.evaluate import head_features, shortlist_logits

        rows = np.sort(np.random.default_rng(99).permutation(len(self.short))[:max_queries])
        sub = FeatureCache(
            [self.q.samples[i] for i in rows], self.q.feats[rows], self.q.desc[rows], None
        )
        q = head_features(self.q_head, sub, self.device)
        d = head_features(self.d_head, self.db, self.device)
        lg = shortlist_logits(self.model.reranker, q, d, self.short.cand[rows])
        return near_far_auc(lg, self.short.label[rows])

    def validate(self) -> dict[str, Any]:
        self.recalibrate()
        weights = DISTANCE_WEIGHTS if self.cfg.fusion else (0.0,)
        if self.cfg.residual_weight and self.cfg.fusion:
            # the classifier's order (0) and weights from min_weight_factor x the trained one
            # up: the logit is a residual over that much distance, and val (next to the train
            # places) trusts it more than the rest of the route does (docs/training.md)
            learnt = round(float(F.softplus(self.rho.detach())), 3)
            factor = float(self.cfg.min_weight_factor)
            floor = factor * min(learnt, float(self.cfg.residual_weight))
            own = {learnt} if factor == 1.0 else set()
            above = [w for w in weights if w >= floor] or [max(weights)]
            weights = tuple(sorted({0.0, *own, *above}))
        edge_weights = self.cfg.edge_weights if self.cfg.fusion else (0.0,)
        m = validate_rerank(
            self.q_head, self.d_head, self.model.reranker, self.val, self.device, RERANK_KS,
            weights, edge_weights,
        )  # fmt: skip
        if self.val.edge is not None:
            m["edge_check"] = self.store.edge_config.to_dict()
        m["train_auc"] = self.train_auc()
        if self.cfg.residual_weight:
            m["learnt_distance_weight"] = float(F.softplus(self.rho.detach()))
        return m

    def calibrate(self, metrics: dict[str, Any]) -> dict[str, Any]:
        """The calibrators of ``p_correct`` for the network as it is, fitted on val
        (:mod:`.calibrate`) at the depth and weights of ``metrics`` (its BatchNorm
        statistics are the ones its validation recomputed)."""
        heads = (self.q_head, self.d_head, self.model.reranker)
        edge_maps = None
        if self.val.edge is not None:  # an event-to-image model: the edge check
            cfg = self.model.config
            edge_maps = (self.store, cfg.query_modality, cfg.database_modality)
        return calibrate(
            heads, self.val, self.db, edge_maps, self.device, metrics,
            self.cfg.target_precision, self.cfg.off_map_budget,
        )  # fmt: skip

    # --- resume -----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "epoch": self.epoch,
            "step": self.step,
            "history": self.history,
            "best_key": self.best_key,
            "optimizer": self.opt.state_dict(),
            "rho": float(self.rho.detach()),
            "rng": self.rng.bit_generator.state,
        }

    def load_state(self, ckpt: dict[str, Any]) -> None:
        self.model.load_state_dict(ckpt["state_dict"])
        st = ckpt["rerank_stage"]
        self.opt.load_state_dict(st["optimizer"])
        with torch.no_grad():
            self.rho.fill_(float(st.get("rho", 0.0)))
        self.epoch, self.step = int(st["epoch"]), int(st["step"])
        self.history, self.best_key = list(st["history"]), st["best_key"]
        self.rng.bit_generator.state = st["rng"]
