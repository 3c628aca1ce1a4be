"""The optimisation loop: one :class:`Trainer` holds model, optimiser, mining cache and RNG."""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from evpr.core.errors import EvprError
from evpr.learning.model.network import CrossModalNet
from evpr.learning.training.config import TrainConfig
from evpr.learning.training.data import InputStore, TripletSet
from evpr.learning.training.losses import classification_loss, contrastive_loss, triplet_loss
from evpr.learning.training.mining import DescriptorCache

log = logging.getLogger(__name__)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam (default) or SGD with momentum (the paper's: lr 0.1); the re-ranker's parameters
    in a group of their own when ``cfg.reranker_lr_mult`` != 1 (its ``lr_mult``)."""
    params: list = [p for p in model.parameters() if p.requires_grad]
    rr = getattr(model, "reranker", None)
    if cfg.reranker_lr_mult != 1.0 and rr is not None:
        own = {id(p) for p in rr.parameters()}
        params = [
            {"params": [p for p in params if id(p) not in own], "lr_mult": 1.0},
            {"params": [p for p in params if id(p) in own], "lr_mult": cfg.reranker_lr_mult},
        ]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(
            params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
        )
    return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def warmup_cosine(
    lr: float, warmup_steps: int, final_lr: float, step: int, progress: float, cosine: bool = True
) -> float:
    """Learning rate at ``step`` with ``progress`` in [0, 1] of the run done: linear warm-up
    over ``warmup_steps``, then cosine decay from ``lr`` to ``lr * final_lr`` (or constant)."""
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    if not cosine:
        return lr * warm
    p = min(1.0, max(0.0, progress))
    return lr * warm * (final_lr + (1.0 - final_lr) * 0.5 * (1.0 + math.cos(math.pi * p)))


def scheduled_lr(cfg: TrainConfig, step: int, progress: float) -> float:
    """:func:`warmup_cosine` with ``cfg``'s rate, warm-up, final rate and schedule."""
    cosine = cfg.schedule != "constant"
    return warmup_cosine(cfg.lr, cfg.warmup_steps, cfg.final_lr, step, progress, cosine)


class Trainer:
    """Runs epochs of triplet training over ``triplets``."""

    def __init__(
        self,
        model: CrossModalNet,
        cfg: TrainConfig,
        store: InputStore,
        triplets: TripletSet,
        device: torch.device,
        amp: bool = False,
        seed: int = 0,
    ):
        if cfg.channels_last:  # NHWC convolutions: 1.6x faster on CPU (benchmarks/bench_train)
            model.to(memory_format=torch.channels_last)
        self.model = model
        self.cfg = cfg
        self.store = store
        self.triplets = triplets
        self.device = device
        self.amp = amp
        self.qmod = model.config.query_modality
        self.dmod = model.config.database_modality
        self.opt = make_optimizer(model, cfg)
        self.cache = DescriptorCache(triplets, self.dmod)
        self.rng = np.random.default_rng(seed)
        self.step = 0
        self.epoch = 0
        self.best_score: float | None = None
        self.best_key: list | None = None  # [eligible, score] of best.pt
        self.history: list[dict[str, Any]] = []
        self.val_seconds = 0.0
        self._losses: list[float] = []
        self._calibrated_at: int | None = None  # step of the last recalibration
        #: returns the fraction of the run done, in [0, 1] (drives the cosine schedule)
        self.progress: Callable[[], float] = lambda: 0.0

    # --- initialisation and precise statistics ----------------------------------------------
    def _sides(self) -> list[tuple[torch.nn.Module, list, str]]:
        """(branch, its train samples, modality) for each distinct branch."""
        anchors = self.triplets.anchors
        pool = [s for p in self.triplets.pools.values() for s in p]
        if self.model.image_branch is self.model.event_branch:  # one shared branch
            return [(self.model.event_branch, anchors + pool, self.qmod)]
        return [
            (self.model.event_branch, anchors, self.qmod),
            (self.model.image_branch, pool, self.dmod),
        ]

    def _inputs(self, samples: list, modality: str, n: int, seed: int) -> list[torch.Tensor]:
        """Evaluation views of a fixed random subset of ``n`` samples, in batches."""
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(samples), min(n, len(samples)), replace=False)
        chosen = [samples[i] for i in sorted(pick)]
        bs = self.cfg.eval_batch_size
        return [
            self._input(torch.from_numpy(self.store.batch(chosen[i : i + bs], modality)))
            for i in range(0, len(chosen), bs)
        ]

    @torch.no_grad()
    def init_netvlad(self) -> None:
        """NetVLAD centres of both branches from k-means of their train features."""
        n = self.cfg.netvlad_init_images
        for branch, samples, mod in self._sides():
            xs = self._inputs(samples, mod, n, int(self.rng.integers(1 << 30)))
            branch.init_netvlad(xs, seed=int(self.rng.integers(1 << 30)))
        self._calibrated_at = None
        log.info("NetVLAD initialised from k-means of %d images per branch", n)

    @torch.no_grad()
    def recalibrate(self) -> None:
        """Precise BatchNorm / NetVLAD-centre statistics of both branches over
        ``cfg.calib_images`` fixed train inputs (before validation and mining refreshes).

        Skipped when nothing changed since the last one (no step since): a run's start
        validates and then refreshes the mining cache at step 0, and the pass, over the same
        inputs, would give the same statistics again."""
        if not self.cfg.calib_images or self._calibrated_at == self.step:
            return
        for k, (branch, samples, mod) in enumerate(self._sides()):
            branch.recalibrate(self._inputs(samples, mod, self.cfg.calib_images, 1000 + k))
        self._calibrated_at = self.step

    def _embed(
        self, branch: torch.nn.Module, x: torch.Tensor, joint: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(retrieval descriptors (B, Dr), classification features (B, F) or None without
        ``joint``: the classification head is then not run at all, nor trained)."""
        x = self._input(x)
        if joint:
            return branch(x)
        return branch.heads_from_backbone(branch.backbone(x))[0], None

    def _input(self, x: torch.Tensor) -> torch.Tensor:
        """A batch on the device, in the model's memory format."""
        x = x.to(self.device)
        return x.contiguous(memory_format=torch.channels_last) if self.cfg.channels_last else x

    # --- one step ---------------------------------------------------------------------------
    def train_step(self, ids: np.ndarray) -> dict[str, float]:
        cfg, tr, dev = self.cfg, self.triplets, self.device
        if (
            self.cache.refreshed_at is None
            or self.step - self.cache.refreshed_at >= cfg.refresh_every
        ):
            self.recalibrate()
            self.cache.refresh(self.model.image_branch, self.store, dev, self.step, self.amp)
        self.model.train()
        anchors = [tr.anchors[i] for i in ids]
        xa = torch.from_numpy(self.store.batch(anchors, self.qmod, self.rng, cfg.min_crop))
        joint = cfg.cls_weight > 0  # L_cls trains the classifier; 0: the descriptor alone
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=self.amp):
            a_retr, a_cls = self._embed(self.model.event_branch, xa, joint)
        negs = self.cache.mine(
            ids, a_retr.detach().float().cpu().numpy(), cfg.n_neg, cfg.n_candidates, self.rng
        )
        # database side: the B positives first, then every anchor's negatives
        cands = [(tr.anchor_pool[a], int(tr.positive[a])) for a in ids]
        neg_cols = []
        for n in negs:
            neg_cols.append(list(range(len(cands), len(cands) + len(n))))
            cands += [(tr.anchor_pool[ids[len(neg_cols) - 1]], int(j)) for j in n]
        samples = [tr.pools[p][j] for p, j in cands]
        xd = torch.from_numpy(self.store.batch(samples, self.dmod, self.rng, cfg.min_crop))
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=self.amp):
            d_retr, d_cls = self._embed(self.model.image_branch, xd, joint)
        b = len(ids)
        mask = np.zeros((b, len(cands)), dtype=bool)
        for r, a in enumerate(ids):
            far = tr.far[a]
            for c, (p, j) in enumerate(cands):
                mask[r, c] = p == tr.anchor_pool[a] and far[j]
        neg_mask = torch.from_numpy(mask).to(dev)
        l_trip, stats = triplet_loss(
            a_retr.float(), d_retr[:b].float(), d_retr.float(), neg_mask, cfg.margin
        )
        l_retr = l_trip  # what the step optimises; the triplet loss is logged either way
        if cfg.retrieval_loss == "infonce":
            l_retr = contrastive_loss(
                a_retr.float(), d_retr[:b].float(), d_retr.float(), neg_mask, cfg.temperature
            )
            stats["infonce"] = float(l_retr.detach())
        if joint:
            k = min(len(c) for c in neg_cols)
            neg_idx = torch.tensor([c[:k] for c in neg_cols], device=dev)
            s_ap = self.model.reranker.pair(a_cls.float(), d_cls[:b].float())
            s_an = self.model.reranker(a_cls.float(), d_cls.float()[neg_idx])
            l_cls = classification_loss(s_ap, s_an)
            loss = l_retr + cfg.cls_weight * l_cls
        else:
            l_cls, loss = torch.full((), float("nan")), l_retr
        lr = scheduled_lr(cfg, self.step, self.progress())
        for g in self.opt.param_groups:
            g["lr"] = lr * g.get("lr_mult", 1.0)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        self.step += 1
        out = {
            "loss": float(loss.detach()),
            "lr": lr,
            "triplet": float(l_trip.detach()),
            "cls": float(l_cls.detach()),
            **stats,
        }
        self._losses.append(out["loss"])
        return out

    # --- epochs -----------------------------------------------------------------------------
    def run_epoch(
        self,
        max_steps: int | None = None,
        deadline: float | None = None,
        on_step: Callable[[int], None] | None = None,
    ) -> bool:
        """One pass over the anchors in random order; True when a limit stopped it.

        ``on_step(step)`` is called after every step (mid-epoch validation).
        """
        self._losses = []
        order = self.rng.permutation(len(self.triplets))
        bs = self.cfg.batch_size
        batches = [order[i : i + bs] for i in range(0, len(order) - bs + 1, bs)] or [order]
        bar = tqdm(batches, desc=f"epoch {self.epoch + 1}", leave=False, unit="step")
        t_step = None
        for ids in bar:
            if max_steps is not None and self.step >= max_steps:
                return True
            if deadline is not None:
                margin = self.val_seconds + (t_step or 0.0) + 5.0
                if time.monotonic() + margin >= deadline:
                    return True
            t = time.monotonic()
            s = self.train_step(ids)
            t_step = time.monotonic() - t
            bar.set_postfix(loss=f"{s['loss']:.3f}", viol=f"{s['violating']:.2f}")
            if on_step is not None:
                on_step(self.step)
            if self.step % 50 == 0:
                nce = f" infonce {s['infonce']:.4f}" if "infonce" in s else ""
                log.info(
                    "step %d lr %.2g loss %.4f (triplet %.4f%s cls %.4f) violating %.2f d_ap %.3f "
                    "d_an %.3f",
                    self.step,
                    s["lr"],
                    s["loss"],
                    s["triplet"],
                    nce,
                    s["cls"],
                    s["violating"],
                    s["d_ap"],
                    s["d_an"],
                )
        return max_steps is not None and self.step >= max_steps

    def epoch_loss(self) -> float | None:
        return float(np.mean(self._losses)) if self._losses else None

    # --- resume -----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "config": self.cfg.to_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "best_score": self.best_score,
            "best_key": self.best_key,
            "history": self.history,
            "optimizer": self.opt.state_dict(),
            "rng": {
                "numpy": self.rng.bit_generator.state,
                "torch": torch.get_rng_state(),
                "python": random.getstate(),
            },
        }

    def load_state(self, ckpt: dict[str, Any]) -> None:
        self.model.load_state_dict(ckpt["state_dict"])
        st = ckpt["train"]
        saved = st["optimizer"]
        if len(saved["param_groups"]) != len(self.opt.param_groups):
            raise EvprError(
                f"cannot resume: the run's optimizer has {len(saved['param_groups'])} parameter "
                f"group(s), this configuration {len(self.opt.param_groups)} (reranker_lr_mult "
                "was changed between 1 and another value); resume with the run's value, or "
                "start a new run (--overwrite)"
            )
        mults = [g.get("lr_mult", 1.0) for g in self.opt.param_groups]
        self.opt.load_state_dict(saved)
        for g, m in zip(self.opt.param_groups, mults, strict=True):  # this config's multiples
            g["lr_mult"] = m
        self.step, self.epoch = int(st["step"]), int(st["epoch"])
        self._calibrated_at = None
        self.best_score = st["best_score"]
        self.best_key = st.get("best_key")
        self.history = list(st["history"])
        self.rng.bit_generator.state = st["rng"]["numpy"]
        torch.set_rng_state(st["rng"]["torch"])
        random.setstate(st["rng"]["python"])
