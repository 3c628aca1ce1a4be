"""``evpr train --stage rerank``: train the re-ranker on what it meets when serving.

Ji et al. train the classifier jointly with retrieval (Sec. III-F, ``L = L_triplet + L_cls``);
in a CPU budget that leaves it underfitted, below the descriptor it is meant to improve
(docs/training.md). This stage, after the retrieval stage, follows R2Former and the Reranking
Transformers instead:

1. freeze what retrieval needs (backbones, retrieval heads: the FAISS descriptors do not move);
2. cache the classification heads' inputs (the backbone maps, or the retrieval head's local
   features with ``cls_input = "retrieval"``, ``lite``'s default) of every train and val input
   of both modalities, several views each (:mod:`.features`);
3. mine each train query's shortlist, the top ``shortlist_k`` database images by the frozen
   descriptor, labelled by GPS within 35 m (:mod:`.shortlists`), plus a few random negatives;
4. train the classification heads of both branches and the MLP (the Count Sketch is fixed) with
   the paper's BCE, ``mean BCE(S_pos, 1) + mean BCE(S_neg, 0)``, over many epochs (seconds each);
5. after each epoch, score every re-ranking depth and fused-score weight on val
   (:mod:`.evaluate`); keep the last epoch with its best choice (``select="last"``), or the
   epoch whose best choice gains most over retrieval (``select="val"``).

The checkpoint (``OUT/best.pt``) is a whole network; its metrics carry the choice
(``best_rerank_k``, ``rerank_distance_weight``, ``rerank_gain``, ``rerank_helps``), which the
export writes into ``model.json`` as the service's defaults.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from evpr.datasets.format import Dataset
from evpr.errors import EvprError
from evpr.events.frame import FrameConfig
from evpr.model.checkpoint import read_checkpoint, save_checkpoint
from evpr.model.config import ModelConfig
from evpr.model.init_weights import is_reranker_key, load_reranker_init
from evpr.model.network import CrossModalNet, calibrate_batchnorm
from evpr.scoring import DISTANCE_WEIGHTS, candidate_sq_distances
from evpr.training.data import InputStore, latlon
from evpr.training.loop import warmup_cosine
from evpr.training.rerank.calibrate import calibrate
from evpr.training.rerank.config import RerankConfig
from evpr.training.rerank.evaluate import ValSet, validate_rerank
from evpr.training.rerank.features import FeatureCache, build_feature_cache
from evpr.training.rerank.shortlists import Shortlists, mine_shortlists, near_far_auc
from evpr.training.rundir import prepare_stage_dir
from evpr.training.validate import RERANK_KS

log = logging.getLogger(__name__)

STAGE_FILES = ("best.pt", "last.pt", "metrics.jsonl", "config.json", "done.json")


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
        self.rng = np.random.default_rng(seed)
        self.pos_radius = cfg.radius_m if cfg.pos_radius_m is None else cfg.pos_radius_m
        qmod, dmod = model.config.query_modality, model.config.database_modality
        model.requires_grad_(False).eval()
        self.q_head = model.event_branch.classification
        self.d_head = model.image_branch.classification
        trainable = {id(p): p for m in self._trainable() for p in m.parameters()}
        for p in trainable.values():
            p.requires_grad_(True)
        self.params = list(trainable.values())
        groups = [{"params": self.params, "weight_decay": cfg.weight_decay}]
        # the fused score's weight, learnt with the classifier (its softplus), when the loss
        # is on the fused score: the classifier then learns what the descriptor misses
        w0 = float(cfg.residual_weight or 0.0)
        self.rho = torch.tensor(math.log(math.expm1(w0)) if w0 else 0.0, device=device)
        if w0:
            self.rho.requires_grad_(True)
            groups.append({"params": [self.rho], "weight_decay": 0.0})
        self.opt = torch.optim.AdamW(groups, lr=cfg.lr)

        def cache(branch, samples, mod, views, name):
            return build_feature_cache(
                branch, store, samples, mod, device, views, self.rng, cfg.min_crop,
                cfg.batch_embed, amp, int(cfg.max_memory_gib * 2**30), out, name,
            )  # fmt: skip

        pool = store.load(ds.samples(database_traverse, "train"), dmod)
        queries = [s for t in ds.traverses for s in store.load(ds.samples(t, "train"), qmod)]
        if not pool or not queries:
            raise EvprError(f"{ds.root}: the train split has no database images or no queries")
        self.db = cache(model.image_branch, pool, dmod, cfg.views, "train database")
        self.q = cache(model.event_branch, queries, qmod, cfg.views, "train queries")
        exclude = None
        if qmod == dmod:  # one modality: a query never meets its own input
            pos = {(s.traverse, s.index): j for j, s in enumerate(pool)}
            exclude = np.array([pos.get((s.traverse, s.index), -1) for s in queries])
        self.short: Shortlists = mine_shortlists(
            self.q.desc,
            self.db.desc,
            latlon(queries),
            latlon(pool),
            cfg.shortlist_k,
            cfg.radius_m,
            exclude,
            cfg.pos_radius_m,
        )
        log.info(
            "re-ranker stage: %d train queries x %d candidates (%.1f positives each, %d forced), "
            "database %d images, %d views",
            len(self.short),
            self.short.cand.shape[1],
            float(self.short.label.sum(1).mean()),
            int(self.short.forced.sum()),
            len(pool),
            cfg.views,
        )
        vs = cfg.val_split
        vdb = store.load(ds.samples(database_traverse, vs), dmod)
        vq = [s for t in ds.traverses for s in store.load(ds.samples(t, vs), qmod)]
        if not vdb or not vq:
            raise EvprError(f"{ds.root}: the {vs} split has no database images or no queries")
        vdb_cache = cache(model.image_branch, vdb, dmod, 1, "val database")
        vq_cache = cache(model.event_branch, vq, qmod, 1, "val queries")
        edges = None  # the edge check: events against images only (evpr.events.edges)
        if qmod == "event" and dmod in ("rgb", "aps"):
            edges = (store.edges(vq_cache.samples, qmod), store.edges(vdb_cache.samples, dmod))
        self.val = ValSet.build(vdb_cache, vq_cache, cfg.radius_m, edges, store.edge_config)
        self.store = store
        self.epoch, self.step = 0, 0
        self.history: list[dict[str, Any]] = []
        self.best_key: list | None = None
        self.steps_per_epoch = math.ceil(len(self.short) / cfg.batch_size)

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
        from evpr.training.rerank.evaluate import head_features, shortlist_logits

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
            heads, self.val, self.db, edge_maps, self.device, metrics, self.cfg.target_precision
        )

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


def _load_model(cfg: ModelConfig, state: dict[str, Any], new_heads: bool) -> CrossModalNet:
    """The network of ``cfg`` with the checkpoint's weights; with ``new_heads`` its heads and
    re-ranker keep their fresh initialisation (they have another shape)."""
    model = CrossModalNet(cfg)
    if not new_heads:
        model.load_state_dict(state)
        return model
    res = model.load_state_dict(
        {k: v for k, v in state.items() if not is_reranker_key(k)}, strict=False
    )
    if res.unexpected_keys or not all(is_reranker_key(k) for k in res.missing_keys):
        raise EvprError(f"the checkpoint does not fit this network: {res}")
    return model


def main(
    checkpoint: Path,
    dataset: Path,
    out: Path,
    cfg: RerankConfig | None = None,
    device: torch.device | str = "cpu",
    resume: bool = False,
    overwrite: bool = False,
    seed: int = 0,
    store: InputStore | None = None,
    init: Path | None = None,
) -> Path:
    """Train the re-ranker of ``checkpoint`` (retrieval frozen); returns ``out/best.pt``.

    Args:
        checkpoint: a trained network (the retrieval stage's ``best.pt``).
        dataset: the dataset it was trained on (train split: shortlists; val: the choice).
        out: the stage directory (``best.pt``, ``last.pt``, ``metrics.jsonl``,
            ``config.json``, ``done.json``).
        cfg: the stage's options (default: ``RerankConfig()``).
        device: a torch device (``evpr.model.device.select_device``).
        store: the retrieval stage's :class:`InputStore` when run after it (its event frames
            are reused); built here otherwise.
        init: an init file or checkpoint (``evpr train --init``) whose carried re-ranker the
            heads start from when they would start fresh and it was built to the same heads
            (:func:`evpr.model.init_weights.load_reranker_init`); else fresh heads.
    """
    t0 = time.monotonic()
    from evpr.model.device import amp_enabled, select_device

    cfg = cfg or RerankConfig()
    out, checkpoint = Path(out), Path(checkpoint)
    dev = device if isinstance(device, torch.device) else select_device(device)
    if prepare_stage_dir(out, resume, overwrite, STAGE_FILES, what="re-ranker stage"):
        log.info("%s: finished re-ranker stage found, nothing to do", out)
        return out / "best.pt"
    ckpt = read_checkpoint(checkpoint)
    mcfg = ModelConfig.from_dict({**ckpt["config"], **cfg.heads})
    tcfg = (ckpt.get("train") or {}).get("config") or {}
    db_trav = tcfg.get("database_traverse", "daytime")
    amp = amp_enabled(dev, tcfg.get("amp", False))
    torch.manual_seed(seed)
    ds = Dataset.open(dataset)
    if db_trav not in ds.traverses:
        raise EvprError(f"{ds.root}: no database traverse {db_trav!r} (have {ds.traverses})")
    spec = ckpt["preprocess"]
    if store is None or store.spec != spec:
        frame = FrameConfig.from_dict(spec["event"].get("frame") or {})
        store = InputStore(ds, spec, frame, float(tcfg.get("cache_scale", 1.25)))
    # heads of another shape are built anew; a checkpoint whose heads already have the shape
    # asked for (a re-ranker stage's, or pretrained ones) is trained on
    new_heads = any(ckpt["config"].get(k) != v for k, v in cfg.heads.items())
    model = _load_model(mcfg, ckpt["state_dict"], new_heads)
    started = load_reranker_init(model, Path(init)) if init is not None and new_heads else None
    if started is not None:
        log.info("re-ranker stage: heads and MLP start from %s", init)
    elif new_heads and mcfg.cls_input == "retrieval" and not model.config.share_branches:
        # both heads read the retrieval head's local features, which the triplet loss aligned
        # across the modalities: heads started alike give aligned classification features
        # from the first step (independently drawn heads: +0.025 on test against +0.034, four
        # runs each on two routes; docs/training.md)
        model.image_branch.classification.load_state_dict(
            model.event_branch.classification.state_dict()
        )
    model.to(dev)
    (out / "config.json").write_text(
        json.dumps(
            {"rerank": cfg.to_dict(), "from": str(checkpoint), "dataset": str(ds.root),
             "device": str(dev), "seed": seed, "model": mcfg.to_dict(), "init": started},
            indent=2,
        ) + "\n"
    )  # fmt: skip
    stage = RerankStage(model, cfg, store, ds, dev, db_trav, out, seed, amp)
    if resume:
        stage.load_state(read_checkpoint(out / "last.pt"))
        log.info("re-ranker stage resumed at epoch %d", stage.epoch)
    deadline = t0 + cfg.max_minutes * 60 if cfg.max_minutes else None
    total = cfg.epochs * stage.steps_per_epoch

    def progress() -> float:
        p = stage.step / max(1, total)
        if deadline is not None:
            p = max(p, (time.monotonic() - t0) / max(1.0, deadline - t0))
        return p

    base = {k: v for k, v in (ckpt.get("metrics") or {}).items() if not isinstance(v, dict)}
    extra = {
        "train": ckpt.get("train"),
        "rerank": {"config": cfg.to_dict(), "from": str(checkpoint)},
    }

    def evaluate_and_save(loss: float | None) -> None:
        m = stage.validate()
        m.update(epoch=stage.epoch, step=stage.step, loss=loss, stage="rerank")
        m["minutes"] = (time.monotonic() - t0) / 60
        # the val split is small (30 places a traverse on the demo route: one query moves a
        # traverse's Recall@1 by 0.03), so an epoch is chosen by its gain averaged with the
        # epochs just before it; ties: its own gain, then its AUC
        gains = [h["rerank_gain"] for h in stage.history] + [m["rerank_gain"]]
        m["smoothed_gain"] = float(np.mean(gains[-cfg.select_window :]))
        stage.history.append({k: v for k, v in m.items() if k not in ("retrieval", "hybrid")})
        with (out / "metrics.jsonl").open("a") as f:
            f.write(json.dumps(m) + "\n")
        log.info(
            "rerank epoch %d: val R@1 retrieval %.3f, classifier@%s %.3f, chosen k=%d w=%g "
            "edge=%g %.3f (gain %+.3f); AUC train %.3f val %.3f",
            stage.epoch, m["mean_r1"], min(m["hybrid_r1_by_k"], key=int),
            m["hybrid_r1_by_k"][min(m["hybrid_r1_by_k"], key=int)], m["best_rerank_k"],
            m["rerank_distance_weight"], m["rerank_edge_weight"], m["fusion"]["r1"],
            m["rerank_gain"], m["train_auc"], m["val_auc"],
        )  # fmt: skip
        key = [m["smoothed_gain"], m["rerank_gain"], m["val_auc"]]
        if cfg.select == "last":  # the latest epoch, with the depth and weight val chose for it
            key = [stage.epoch]
        metrics = {**base, **m, "retrieval_stage": base}
        if stage.best_key is None or key > stage.best_key:
            stage.best_key = key
            save_checkpoint(
                out / "best.pt", model, stage.epoch, metrics, extra=extra, preprocess=spec
            )
        save_checkpoint(
            out / "last.pt", model, stage.epoch, metrics, preprocess=spec,
            extra={**extra, "rerank_stage": stage.state()},
        )  # fmt: skip

    try:
        if not resume:
            evaluate_and_save(None)  # the joint training's classifier: epoch 0
        while stage.epoch < cfg.epochs:
            if deadline is not None and time.monotonic() >= deadline:
                log.info("re-ranker stage: time limit reached after %d epochs", stage.epoch)
                break
            loss = stage.run_epoch(progress)
            if stage.epoch % cfg.val_every == 0 or stage.epoch == cfg.epochs:
                evaluate_and_save(loss)
        if not stage.history or stage.history[-1]["epoch"] != stage.epoch:
            evaluate_and_save(None)
        best_ckpt = read_checkpoint(out / "best.pt")
        if "calibration" not in best_ckpt["metrics"]:  # fitted once, on the network kept
            model.load_state_dict(best_ckpt["state_dict"])
            best = {**best_ckpt["metrics"], "calibration": stage.calibrate(best_ckpt["metrics"])}
            save_checkpoint(
                out / "best.pt", model, best_ckpt["epoch"], best, extra=extra, preprocess=spec
            )
    finally:
        stage.close()
    best = read_checkpoint(out / "best.pt")["metrics"]
    (out / "done.json").write_text(
        json.dumps(
            {"epochs": stage.epoch, "steps": stage.step, "best_epoch": best["epoch"],
             "rerank_gain": best["rerank_gain"], "best_rerank_k": best["best_rerank_k"],
             "rerank_distance_weight": best["rerank_distance_weight"],
             "rerank_edge_weight": best.get("rerank_edge_weight", 0.0),
             "minutes": (time.monotonic() - t0) / 60},
            indent=2,
        ) + "\n"
    )  # fmt: skip
    log.info(
        "re-ranker stage done: best epoch %d, val gain %+.3f (k=%d, w=%g, edge %g), %.1f min",
        best["epoch"], best["rerank_gain"], best["best_rerank_k"],
        best["rerank_distance_weight"], best.get("rerank_edge_weight", 0.0),
        (time.monotonic() - t0) / 60,
    )  # fmt: skip
    return out / "best.pt"
