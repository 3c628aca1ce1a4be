"""The retrieval stage of ``evpr train`` (Ji et al., Sec. III-D..F): ``L = L_triplet + L_cls``.

:func:`evpr.learning.training.train.main` checks and resolves its arguments into
:class:`evpr.learning.training.options.RetrievalOptions`; :class:`RetrievalStage` sets the stage up
(configs, run files, inputs, network, trainer) and :meth:`RetrievalStage.run` trains it: a
validation at the start (not on resume), after every epoch and every ``val_every`` steps, each
keeping the best checkpoint (``OUT/<best>``) and the resumable one (``OUT/last.pt``);
``done.json`` at the end.
"""

from __future__ import annotations

import json
import logging
import random
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evpr.core.errors import EvprError
from evpr.core.preprocess import default_spec
from evpr.datasets.format import Dataset
from evpr.events.frame import FrameConfig
from evpr.learning.model.backbone import load_vgg16_weights
from evpr.learning.model.checkpoint import read_checkpoint, save_checkpoint
from evpr.learning.model.config import ModelConfig, get_preset
from evpr.learning.model.device import amp_enabled
from evpr.learning.model.init_weights import load_init
from evpr.learning.model.network import CrossModalNet
from evpr.learning.training.config import TrainConfig
from evpr.learning.training.data import InputStore, build_eval_split, build_triplets
from evpr.learning.training.loop import Trainer
from evpr.learning.training.options import RetrievalOptions, new_train_config
from evpr.learning.training.validate import validate

#: the name its messages always had in ``train.log`` (``evpr.learning.training.train``, its caller's)
log = logging.getLogger("evpr.learning.training.train")

#: ``n_epochs`` of a run that a step or time limit ends (and no ``epochs`` was given).
UNLIMITED_EPOCHS = 10**9


def seed_all(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def progress_fn(
    trainer: Trainer, max_steps: int | None, deadline: float | None, n_epochs: int
) -> Callable[[], float]:
    """The fraction of the run done, by whichever limit ends it first (steps, time, epochs)."""
    t_start, s_start = time.monotonic(), trainer.step
    per_epoch = max(1, len(trainer.triplets) // trainer.cfg.batch_size)

    def progress() -> float:
        p = [trainer.step / (n_epochs * per_epoch)] if n_epochs < UNLIMITED_EPOCHS else [0.0]
        if max_steps is not None:
            p.append(trainer.step / max(1, max_steps))
        if deadline is not None:
            # the time left for steps: the final validation is budgeted in
            left = deadline - t_start - trainer.val_seconds
            p.append((time.monotonic() - t_start) / max(1.0, left))
        if deadline is None and max_steps is None and n_epochs >= UNLIMITED_EPOCHS:
            p.append((trainer.step - s_start) / per_epoch)
        return min(1.0, max(p))

    return progress


def _write_json(path: Path, obj: Any, **kw: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, **kw) + "\n")


class RetrievalStage:
    """The retrieval stage's state: configs, dataset, inputs, network and :class:`Trainer`.

    Construction does the set-up in the order a run always did it (configs, seeding, dataset,
    run files, inputs, network, initial weights): the random numbers a seed gives are drawn in
    the same order.
    """

    def __init__(self, opts: RetrievalOptions):
        self.opts = opts
        self.out = opts.out
        self.best_path = opts.out / opts.best
        self.last = read_checkpoint(opts.out / "last.pt") if opts.resume else None
        self.cfg, self.tcfg = self._configs()
        self.amp = amp_enabled(opts.device, self.tcfg.amp)
        seed_all(opts.seed)
        self._open_dataset()
        self._write_run_files()
        self._load_inputs()
        self.model = CrossModalNet(self.cfg).to(opts.device)
        self.trainer = Trainer(
            self.model, self.tcfg, self.store, self.triplets, opts.device, self.amp, opts.seed
        )
        self._start_weights()
        limit_epochs = opts.epochs is not None or not opts.limited
        self.n_epochs = self.tcfg.epochs if limit_epochs else UNLIMITED_EPOCHS
        self.trainer.progress = progress_fn(
            self.trainer, opts.max_steps, opts.deadline, self.n_epochs
        )

    # --- set-up -----------------------------------------------------------------------------
    def _configs(self) -> tuple[ModelConfig, TrainConfig]:
        """(model, training) configs: the resumed run's (training overrides on top), or new."""
        o = self.opts
        if self.last is not None:
            cfg = ModelConfig.from_dict(self.last["config"])
            tcfg = TrainConfig(**{**self.last["train"]["config"], **o.train_overrides})
        else:
            m_over = dict(o.model_overrides)
            # one network for both sides when they are one modality (Table II baselines)
            m_over.setdefault("share_branches", o.query_modality == o.database_modality)
            cfg = get_preset(
                o.preset,
                query_modality=o.query_modality,
                database_modality=o.database_modality,
                **m_over,
            )
            tcfg = new_train_config(
                o.preset, o.positives, o.optimizer, o.lr, o.epochs, o.train_overrides
            )
        if o.epochs is not None:
            tcfg.epochs = int(o.epochs)
        return cfg, tcfg

    def _open_dataset(self) -> None:
        """The dataset, its event-frame config and the network's preprocessing spec."""
        self.ds = ds = Dataset.open(self.opts.dataset)
        db_trav = self.tcfg.database_traverse
        if db_trav not in ds.traverses:
            raise EvprError(f"{ds.root}: no database traverse {db_trav!r} (have {ds.traverses})")
        self.frame_cfg = FrameConfig(
            window_us=int(ds.meta.get("window_us", FrameConfig().window_us))
        )
        sw, sh = ds.sensor
        self.spec = default_spec(
            self.cfg.input_width, self.cfg.input_height, sw, sh, self.frame_cfg.to_dict()
        )

    def _write_run_files(self) -> None:
        """``args.json`` and ``config.json``; logs what is trained."""
        o, cfg = self.opts, self.cfg
        argv = o.argv if o.argv is not None else sys.argv
        _write_json(
            self.out / "args.json", {"argv": argv, "args": dict(o.recorded_args)}, default=str
        )
        _write_json(
            self.out / "config.json",
            {
                "model": cfg.to_dict(),
                "train": self.tcfg.to_dict(),
                "preprocess": self.spec,
                "dataset": str(self.ds.root),
                "device": str(o.device),
                "seed": o.seed,
            },
        )
        log.info(
            "training %s (%s -> %s) on %s, device %s%s", cfg.name, cfg.query_modality,
            cfg.database_modality, self.ds.root, o.device, ", bf16 autocast" if self.amp else "",
        )  # fmt: skip

    def _load_inputs(self) -> None:
        """The input store, the train triplets and the val split."""
        ds, cfg, tcfg = self.ds, self.cfg, self.tcfg
        qmod, dmod, db_trav = cfg.query_modality, cfg.database_modality, tcfg.database_traverse
        self.store = InputStore(
            ds, self.spec, self.frame_cfg, tcfg.cache_scale, self.opts.cache_dir
        )
        self.triplets = build_triplets(
            ds, self.store, qmod, dmod, tcfg.positives, db_trav, "train",
            tcfg.pos_radius_m, tcfg.neg_radius_m,
        )  # fmt: skip
        self.val = build_eval_split(
            ds, self.store, qmod, dmod, tcfg.val_split, db_trav, tcfg.val_max_queries,
            self.opts.seed,
        )  # fmt: skip

    def _start_weights(self) -> None:
        """The resumed state, the ``init`` file's branches (no k-means of random features), or
        the VGG16 weights (if given) and NetVLAD's k-means initialisation."""
        o, trainer = self.opts, self.trainer
        if self.last is not None:
            trainer.load_state(self.last)
            log.info(
                "resumed from %s at step %d (epoch %d)", self.out / "last.pt", trainer.step,
                trainer.epoch,
            )  # fmt: skip
        elif o.init:
            info = load_init(self.model, o.init)
            conf = json.loads((self.out / "config.json").read_text())
            _write_json(self.out / "config.json", {**conf, "init": info})
        else:
            if o.vgg_weights:
                load_vgg16_weights(self.model.event_branch.backbone, o.vgg_weights)
                load_vgg16_weights(self.model.image_branch.backbone, o.vgg_weights)
            trainer.init_netvlad()

    # --- the run ----------------------------------------------------------------------------
    def run(self) -> tuple[Path, InputStore]:
        """Train to the first limit; returns the best checkpoint and the inputs loaded."""
        trainer, o = self.trainer, self.opts
        if self.last is None:
            self.evaluate_and_save("init")
        stop = o.max_steps == 0  # zero-shot: the initial network is the result
        while trainer.epoch < self.n_epochs and not stop:
            stop = trainer.run_epoch(
                max_steps=o.max_steps, deadline=o.deadline, on_step=self._on_step
            )
            trainer.epoch += 1
            self.evaluate_and_save(f"epoch{trainer.epoch}")
        self._finish()
        return self.best_path, self.store

    def _on_step(self, step: int) -> None:
        if self.tcfg.val_every and step % self.tcfg.val_every == 0:
            self.evaluate_and_save(f"step{step}")

    def _finish(self) -> None:
        """``done.json`` and the closing log line."""
        trainer = self.trainer
        done = {"steps": trainer.step, "epochs": trainer.epoch, "best_score": trainer.best_score,
                "minutes": self.opts.minutes()}  # fmt: skip
        _write_json(self.out / "done.json", done)
        log.info(
            "done: %d steps, %d epochs, best %s %.3f, %.1f min", trainer.step, trainer.epoch,
            self.tcfg.select, trainer.best_score, self.opts.minutes(),
        )  # fmt: skip

    # --- validation and checkpoints ---------------------------------------------------------
    def evaluate_and_save(self, tag: str) -> float:
        """Validate (``tag``: init, epochN, stepN), record the metrics (``metrics.jsonl``) and
        save the checkpoints; returns the selection score."""
        tv = time.monotonic()
        metrics = self.validate(tag)
        self.trainer.history.append(metrics)
        with (self.out / "metrics.jsonl").open("a") as f:
            f.write(json.dumps(metrics) + "\n")
        log.info(
            "val %s step %d: mean R@1 retrieval %.3f hybrid %.3f (chance %.3f, distinct top-1 "
            "%.2f) [%.0f s]", tag, self.trainer.step, metrics["mean_r1"],
            metrics["mean_hybrid_r1"], metrics["chance"], metrics["top1_distinct"],
            time.monotonic() - tv,
        )  # fmt: skip
        self.save_checkpoints(metrics)
        self.trainer.val_seconds = time.monotonic() - tv
        return metrics["score"]

    def validate(self, tag: str) -> dict[str, Any]:
        """The val metrics of the network now (:func:`evpr.learning.training.validate.validate`), with
        the run's position, its ``score`` and whether it is ``eligible`` as the best."""
        trainer, tcfg, cfg = self.trainer, self.tcfg, self.cfg
        trainer.recalibrate()
        metrics = validate(
            self.model, self.store, self.val, cfg.query_modality, cfg.database_modality,
            self.opts.device, tcfg.rerank_k, tcfg.eval_batch_size, self.amp,
            classifier_trained=tcfg.cls_weight > 0,
        )  # fmt: skip
        metrics.update(
            {"epoch": trainer.epoch, "step": trainer.step, "tag": tag,
             "train_minutes": self.opts.minutes(), "train_loss": trainer.epoch_loss()}
        )  # fmt: skip
        score = metrics["mean_hybrid_r1"] if tcfg.select == "hybrid" else metrics["mean_r1"]
        metrics["score"] = float(np.nan_to_num(score, nan=-1.0))
        # checkpoints from the first select_from of the run only compete among themselves
        metrics["eligible"] = bool(trainer.progress() >= tcfg.select_from)
        return metrics

    def save_checkpoints(self, metrics: dict[str, Any]) -> None:
        """``best`` when ``metrics`` beat the best so far (with ``select="last"``: always), and
        ``last.pt`` with the trainer's state."""
        trainer, tcfg, score = self.trainer, self.tcfg, metrics["score"]
        # select="last": every validation's checkpoint replaces the one before
        newest = [True, trainer.step, len(trainer.history)]
        key = newest if tcfg.select == "last" else [metrics["eligible"], score]
        if trainer.best_key is None or key > trainer.best_key:
            trainer.best_score, trainer.best_key = score, key
            extra = {"train": {"config": tcfg.to_dict(), "step": trainer.step}}
            save_checkpoint(
                self.best_path, self.model, trainer.epoch, metrics, preprocess=self.spec,
                extra=extra,
            )  # fmt: skip
            if tcfg.select == "last":
                log.info("latest checkpoint (select=last; val %.3f) -> %s", score, self.best_path)
            else:
                log.info("new best (%s %.3f) -> %s", tcfg.select, score, self.best_path)
        save_checkpoint(
            self.out / "last.pt", self.model, trainer.epoch, metrics, preprocess=self.spec,
            extra={"train": trainer.state()},
        )  # fmt: skip
