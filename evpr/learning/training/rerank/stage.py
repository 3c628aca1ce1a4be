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
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evpr.core.errors import EvprError
from evpr.datasets.format import Dataset
from evpr.events.frame import FrameConfig
from evpr.learning.model.checkpoint import read_checkpoint, save_checkpoint
from evpr.learning.model.config import ModelConfig
from evpr.learning.model.init_weights import is_reranker_key, load_reranker_init
from evpr.learning.model.network import CrossModalNet
from evpr.learning.training.data import InputStore
from evpr.learning.training.rerank.config import RerankConfig
from evpr.learning.training.rerank.trainer import RerankStage
from evpr.learning.training.rundir import prepare_stage_dir

log = logging.getLogger(__name__)

__all__ = ["STAGE_FILES", "RerankStage", "main"]

STAGE_FILES = ("best.pt", "last.pt", "metrics.jsonl", "config.json", "done.json")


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
        device: a torch device (``evpr.learning.model.device.select_device``).
        store: the retrieval stage's :class:`InputStore` when run after it (its event frames
            are reused); built here otherwise.
        init: an init file or checkpoint (``evpr train --init``) whose carried re-ranker the
            heads start from when they would start fresh and it was built to the same heads
            (:func:`evpr.learning.model.init_weights.load_reranker_init`); else fresh heads.
    """
    t0 = time.monotonic()
    from evpr.learning.model.device import amp_enabled, select_device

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
    model, started = _start_model(mcfg, ckpt, cfg, init)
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
    run = _StageRun(stage, ckpt, checkpoint, spec, t0)
    try:
        run.train(resume)
    finally:
        stage.close()
    return run.finish()


def _start_model(
    mcfg: ModelConfig, ckpt: dict[str, Any], cfg: RerankConfig, init: Path | None
) -> tuple[CrossModalNet, dict[str, Any] | None]:
    """The stage's network (``mcfg``: the checkpoint's config with the stage's heads) and what
    ``init`` loaded into it (None: nothing).

    Heads of another shape are built anew; a checkpoint whose heads already have the shape
    asked for (a re-ranker stage's, or pretrained ones) is trained on."""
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
    return model, started


class _StageRun:
    """One call of :func:`main` on a :class:`RerankStage`: its limits, a checkpoint and a
    ``metrics.jsonl`` line per validation, the calibration of the network kept, ``done.json``.
    """

    def __init__(
        self, stage: RerankStage, ckpt: dict[str, Any], checkpoint: Path, spec: dict, t0: float
    ):
        cfg = stage.cfg
        self.stage, self.cfg, self.out, self.spec, self.t0 = stage, cfg, stage.out, spec, t0
        self.deadline = t0 + cfg.max_minutes * 60 if cfg.max_minutes else None
        self.total = cfg.epochs * stage.steps_per_epoch
        #: the retrieval stage's own metrics (the checkpoint's, nested ones aside)
        self.base = {
            k: v for k, v in (ckpt.get("metrics") or {}).items() if not isinstance(v, dict)
        }
        self.extra = {
            "train": ckpt.get("train"),
            "rerank": {"config": cfg.to_dict(), "from": str(checkpoint)},
        }

    def minutes(self) -> float:
        return (time.monotonic() - self.t0) / 60

    def progress(self) -> float:
        """The fraction of the stage done, by epochs or by ``max_minutes``."""
        p = self.stage.step / max(1, self.total)
        if self.deadline is not None:
            p = max(p, (time.monotonic() - self.t0) / max(1.0, self.deadline - self.t0))
        return p

    def train(self, resume: bool) -> None:
        """Epochs to ``cfg.epochs`` (or the time limit), validating every ``val_every`` and
        after the last; then the calibration of the best network."""
        stage, cfg = self.stage, self.cfg
        if not resume:
            self.evaluate_and_save(None)  # the joint training's classifier: epoch 0
        while stage.epoch < cfg.epochs:
            if self.deadline is not None and time.monotonic() >= self.deadline:
                log.info("re-ranker stage: time limit reached after %d epochs", stage.epoch)
                break
            loss = stage.run_epoch(self.progress)
            if stage.epoch % cfg.val_every == 0 or stage.epoch == cfg.epochs:
                self.evaluate_and_save(loss)
        if not stage.history or stage.history[-1]["epoch"] != stage.epoch:
            self.evaluate_and_save(None)
        self._calibrate_best()

    def evaluate_and_save(self, loss: float | None) -> None:
        """Validate, append to ``metrics.jsonl`` and the history, save ``best.pt`` (when the
        epoch is chosen) and ``last.pt``."""
        stage, cfg, out = self.stage, self.cfg, self.out
        m = stage.validate()
        m.update(epoch=stage.epoch, step=stage.step, loss=loss, stage="rerank")
        m["minutes"] = self.minutes()
        # the val split is small (30 places a traverse on the demo route: one query moves a
        # traverse's Recall@1 by 0.03), so an epoch is chosen by its gain averaged with the
        # epochs just before it; ties: its own gain, then its AUC
        gains = [h["rerank_gain"] for h in stage.history] + [m["rerank_gain"]]
        m["smoothed_gain"] = float(np.mean(gains[-cfg.select_window :]))
        stage.history.append({k: v for k, v in m.items() if k not in ("retrieval", "hybrid")})
        with (out / "metrics.jsonl").open("a") as f:
            f.write(json.dumps(m) + "\n")
        _log_epoch(stage.epoch, m)
        key = [m["smoothed_gain"], m["rerank_gain"], m["val_auc"]]
        if cfg.select == "last":  # the latest epoch, with the depth and weight val chose for it
            key = [stage.epoch]
        metrics = {**self.base, **m, "retrieval_stage": self.base}
        if stage.best_key is None or key > stage.best_key:
            stage.best_key = key
            save_checkpoint(
                out / "best.pt", stage.model, stage.epoch, metrics, extra=self.extra,
                preprocess=self.spec,
            )  # fmt: skip
        save_checkpoint(
            out / "last.pt", stage.model, stage.epoch, metrics, preprocess=self.spec,
            extra={**self.extra, "rerank_stage": stage.state()},
        )  # fmt: skip

    def _calibrate_best(self) -> None:
        """The calibrators of ``p_correct``, fitted once, on the network kept (``best.pt``)."""
        best_ckpt = read_checkpoint(self.out / "best.pt")
        if "calibration" in best_ckpt["metrics"]:
            return
        self.stage.model.load_state_dict(best_ckpt["state_dict"])
        best = {**best_ckpt["metrics"], "calibration": self.stage.calibrate(best_ckpt["metrics"])}
        save_checkpoint(
            self.out / "best.pt", self.stage.model, best_ckpt["epoch"], best, extra=self.extra,
            preprocess=self.spec,
        )  # fmt: skip

    def finish(self) -> Path:
        """``done.json`` (the choice of the best epoch) and the closing log line; returns
        ``best.pt``."""
        stage, out = self.stage, self.out
        best = read_checkpoint(out / "best.pt")["metrics"]
        (out / "done.json").write_text(
            json.dumps(
                {"epochs": stage.epoch, "steps": stage.step, "best_epoch": best["epoch"],
                 "rerank_gain": best["rerank_gain"], "best_rerank_k": best["best_rerank_k"],
                 "rerank_distance_weight": best["rerank_distance_weight"],
                 "rerank_edge_weight": best.get("rerank_edge_weight", 0.0),
                 "minutes": self.minutes()},
                indent=2,
            ) + "\n"
        )  # fmt: skip
        log.info(
            "re-ranker stage done: best epoch %d, val gain %+.3f (k=%d, w=%g, edge %g), %.1f min",
            best["epoch"], best["rerank_gain"], best["best_rerank_k"],
            best["rerank_distance_weight"], best.get("rerank_edge_weight", 0.0), self.minutes(),
        )  # fmt: skip
        return out / "best.pt"


def _log_epoch(epoch: int, m: dict[str, Any]) -> None:
    """One validation's line: retrieval, the shallowest classifier depth, the chosen fusion."""
    k0 = min(m["hybrid_r1_by_k"], key=int)
    log.info(
        "rerank epoch %d: val R@1 retrieval %.3f, classifier@%s %.3f, chosen k=%d w=%g "
        "edge=%g %.3f (gain %+.3f); AUC train %.3f val %.3f",
        epoch, m["mean_r1"], k0, m["hybrid_r1_by_k"][k0], m["best_rerank_k"],
        m["rerank_distance_weight"], m["rerank_edge_weight"], m["fusion"]["r1"],
        m["rerank_gain"], m["train_auc"], m["val_auc"],
    )  # fmt: skip
