"""``evpr train``: the training stage (Ji et al., Sec. III-D..F).

Each step: a batch of anchors (query-modality inputs of train samples, every traverse) goes
through the query branch; for each anchor NetVLAD-style hard negatives are mined from the
descriptor cache (:mod:`evpr.training.mining`); its positive and negatives go through the
database branch; ``L = L_triplet + L_cls`` (:mod:`evpr.training.losses`). Every epoch (and when
a step or time limit stops the run) the val split is evaluated (Recall@N, retrieval and
re-ranked) and the best checkpoint kept as ``RUN_DIR/best.pt``.

Run directory: ``train.log``, ``args.json`` (argv and arguments), ``config.json`` (resolved
model + training config), ``metrics.jsonl`` (one line per validation), ``best.pt``,
``last.pt`` (with optimizer state, for ``--resume``), ``done.json`` when finished.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evpr.datasets.format import Dataset
from evpr.errors import EvprError, is_int_at_least
from evpr.events.frame import FrameConfig
from evpr.model.backbone import load_vgg16_weights
from evpr.model.checkpoint import read_checkpoint, save_checkpoint
from evpr.model.config import ModelConfig, get_preset
from evpr.model.device import amp_enabled, select_device
from evpr.model.init_weights import load_init, resolve_init
from evpr.model.network import CrossModalNet
from evpr.preprocess import default_spec
from evpr.training.config import TrainConfig, train_config
from evpr.training.data import InputStore, build_eval_split, build_triplets
from evpr.training.loop import Trainer
from evpr.training.rerank.config import PREFIX as RERANK_PREFIX
from evpr.training.rerank.config import RerankConfig, rerank_config
from evpr.training.rundir import prepare_stage_dir
from evpr.training.validate import validate

log = logging.getLogger(__name__)

RUN_FILES = ("best.pt", "last.pt", "metrics.jsonl", "train.log", "config.json", "args.json")
#: ``stage``: both stages (retrieval, then the re-ranker on its shortlists), or one of them.
STAGES = ("all", "retrieval", "rerank")
#: With ``stage="all"`` the retrieval stage's best checkpoint; ``best.pt`` is the final network.
RETRIEVAL_BEST = "retrieval.pt"
#: The re-ranker stage's directory inside RUN_DIR.
RERANK_DIR = "rerank"
#: Adam's rate when ``init`` is given and ``lr`` is not: fine-tuning a pretrained network at the
#: from-scratch 1e-3 undid part of what it knew (docs/training.md, "Initial weights").
FINETUNE_LR = 1e-4


def _seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _split_overrides(
    overrides: dict[str, Any],
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(model, training, re-ranker stage) options; ``rerank_<field>`` names a stage field."""
    model_fields = set(get_preset("tiny").to_dict())
    train_fields = TrainConfig.fields()
    rerank_fields = RerankConfig.fields()
    m, t, r = {}, {}, {}
    for k, v in overrides.items():
        if k in train_fields:
            t[k] = v
        elif k in model_fields:
            m[k] = v
        elif k.startswith(RERANK_PREFIX) and k[len(RERANK_PREFIX) :] in rerank_fields:
            r[k[len(RERANK_PREFIX) :]] = v
        else:
            raise EvprError(f"unknown option {k!r}: not a model, training or re-ranker field")
    return m, t, r


def _new_train_config(preset: str, a: dict[str, Any], t_over: dict[str, Any]) -> TrainConfig:
    """The training config of a new run: the preset's defaults, :func:`main`'s own options
    (``a``: its arguments) and the training overrides (``--set``)."""
    return train_config(
        preset,
        positives=a["positives"],
        optimizer=a["optimizer"],
        lr=a["lr"],
        epochs=a["epochs"],
        **t_over,
    )


def _attach_log(out: Path) -> tuple[logging.Handler, int]:
    root = logging.getLogger("evpr")
    h = logging.FileHandler(out / "train.log")
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    h.setLevel(logging.INFO)
    old = root.level
    if root.getEffectiveLevel() > logging.INFO:
        root.setLevel(logging.INFO)
    root.addHandler(h)
    return h, old


def _check_limits(max_steps, max_minutes, threads) -> None:
    """``max_steps`` and ``threads`` integers >= 1, ``max_minutes`` > 0 (each None: unset)."""
    for name, v in (("max_steps", max_steps), ("threads", threads)):
        if v is not None and not is_int_at_least(v, 1):
            raise EvprError(f"{name} must be an integer >= 1, got {v!r}")
    if max_minutes is not None and not max_minutes > 0:
        raise EvprError(f"max_minutes must be positive, got {max_minutes!r}")


def _prepare_out(out: Path, resume: bool, overwrite: bool, best: str = "best.pt") -> bool:
    """Returns True when a finished retrieval stage is already there (its ``best`` and
    ``done.json``): nothing is to be done for it. ``overwrite`` also discards the re-ranker
    stage."""
    files = (*RUN_FILES, RETRIEVAL_BEST)
    return prepare_stage_dir(out, resume, overwrite, files, best, "run", (RERANK_DIR,))


def _progress_fn(
    trainer: Trainer, max_steps: int | None, deadline: float | None, n_epochs: int
) -> Callable[[], float]:
    """The fraction of the run done, by whichever limit ends it first (steps, time, epochs)."""
    t_start, s_start = time.monotonic(), trainer.step
    per_epoch = max(1, len(trainer.triplets) // trainer.cfg.batch_size)

    def progress() -> float:
        p = [trainer.step / (n_epochs * per_epoch)] if n_epochs < 10**9 else [0.0]
        if max_steps is not None:
            p.append(trainer.step / max(1, max_steps))
        if deadline is not None:
            # the time left for steps: the final validation is budgeted in
            left = deadline - t_start - trainer.val_seconds
            p.append((time.monotonic() - t_start) / max(1.0, left))
        if deadline is None and max_steps is None and n_epochs >= 10**9:
            p.append((trainer.step - s_start) / per_epoch)
        return min(1.0, max(p))

    return progress


def main(
    dataset: Path,
    out: Path,
    preset: str = "lite",
    max_steps: int | None = None,
    max_minutes: float | None = None,
    epochs: int | None = None,
    device: str = "auto",
    resume: bool = False,
    positives: str | None = None,
    query_modality: str = "event",
    database_modality: str = "rgb",
    seed: int = 0,
    optimizer: str | None = None,
    lr: float | None = None,
    overwrite: bool = False,
    cache_dir: Path | None = None,
    vgg_weights: Path | None = None,
    init: str | Path | None = None,
    threads: int | None = None,
    stage: str = "all",
    from_checkpoint: Path | None = None,
    argv: list[str] | None = None,
    **overrides: Any,
) -> Path:
    """Train a network on ``dataset``; returns the path of the final checkpoint
    (``out/best.pt``).

    ``stage="all"`` (default) trains retrieval (``L = L_triplet + L_cls``; its best checkpoint
    is ``out/retrieval.pt``), then the re-ranker on the frozen retriever's shortlists
    (:mod:`evpr.training.rerank.stage`, in ``out/rerank/``), and writes the result as
    ``out/best.pt``. ``stage="retrieval"`` stops after the first (its best is ``out/best.pt``);
    ``stage="rerank"`` runs the second alone on ``from_checkpoint``, into ``out``.

    Args:
        dataset: dataset directory (``docs/dataset-format.md``).
        out: run directory.
        preset: model preset (``paper``, ``lite``, ``tiny``).
        max_steps: stop after this many optimisation steps in all (resume included).
        max_minutes: stop after this many minutes of wall time of this call (set-up included;
            the final validation is budgeted in).
        epochs: number of epochs (default: the preset's, when no other limit is given).
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda[:N]``.
        resume: continue the run in ``out`` from ``last.pt``.
        positives: ``database`` (daytime images, the default) or ``same`` (same traverse).
        query_modality, database_modality: ``event``/``rgb``/``aps`` (Table II baselines:
            rgb->rgb, aps->aps, event->event).
        seed: seeds Python, numpy and torch.
        optimizer, lr: ``adam`` (default, lr 1e-3) or ``sgd`` (the paper's, lr 0.1).
        overwrite: discard a previous run in ``out``.
        cache_dir: keep event frames on disk here (reused across runs).
        vgg_weights: a local torchvision-format VGG16 state dict to initialise the backbones.
        init: start both branches (backbones, retrieval heads, NetVLAD centres) from an evpr
            checkpoint or init file of the same architecture, or ``"pretrained"``: the
            preset's shipped weights (:mod:`evpr.model.init_weights`); NetVLAD's k-means
            initialisation is then skipped, and the learning rate defaults to
            :data:`FINETUNE_LR` (``lr`` overrides it). Recorded in ``config.json``. The
            re-ranker stage's fresh heads start from the re-ranker the file carries, if it has
            one built to the same heads (with ``stage="rerank"`` that is all it is used for).
        threads: CPU threads for torch and OpenCV (None: torch's default). On a 2-core machine
            shared with other work, 1 thread was 1.3-5x faster per step than 2 (OpenMP threads
            spin while their partner is descheduled); see docs/training.md.
        stage: ``all``, ``retrieval`` or ``rerank`` (see above).
        from_checkpoint: the trained network whose re-ranker ``stage="rerank"`` trains.
        argv: the command line, recorded in ``args.json``.
        overrides: further ModelConfig or TrainConfig fields (e.g. ``batch_size=16``), or
            re-ranker stage fields prefixed ``rerank_`` (``rerank_epochs=20``; see
            :class:`evpr.training.rerank.config.RerankConfig`).
    """
    t0 = time.monotonic()
    dataset, out = Path(dataset), Path(out)
    args = {k: (str(v) if isinstance(v, Path) else v) for k, v in locals().items() if k != "t0"}
    args.pop("overrides", None)
    args.update(overrides)
    _check_limits(max_steps, max_minutes, threads)
    if stage not in STAGES:
        raise EvprError(f"stage={stage!r}: expected one of {', '.join(STAGES)}")
    if (stage == "rerank") != (from_checkpoint is not None):
        raise EvprError("--from CKPT goes with --stage rerank, and --stage rerank needs it")
    if init is not None and vgg_weights is not None:
        raise EvprError("--init and --vgg-weights both start the branches: give one")
    _, t_over, r_over = _split_overrides(overrides)
    if stage == "rerank":  # the stage's defaults are those of the checkpoint's preset
        preset = read_checkpoint(from_checkpoint)["config"].get("name", preset)
        if init is not None:  # its carried re-ranker only (the branches are the checkpoint's)
            args["init"] = str(resolve_init(init, preset))
    else:  # bad options fail before anything is written
        if init is not None:
            args["init"] = str(resolve_init(init, preset))
            if lr is None and args["optimizer"] != "sgd":
                args["lr"] = FINETUNE_LR
        _new_train_config(preset, args, t_over)
    rcfg = rerank_config(preset, **r_over)
    best = RETRIEVAL_BEST if stage == "all" else "best.pt"
    # with both stages, --resume of a run whose retrieval stage finished resumes the re-ranker
    done = stage == "all" and (out / "done.json").is_file() and (out / best).is_file()
    finished = stage == "rerank" or _prepare_out(out, resume and not done, overwrite, best)
    if finished and stage == "retrieval":
        log.info("%s: finished run found, nothing to do (pass overwrite=True to retrain)", out)
        return out / "best.pt"
    out.mkdir(parents=True, exist_ok=True)
    handler, old_level = _attach_log(out)
    old_threads = torch.get_num_threads()
    if threads:
        import cv2

        torch.set_num_threads(int(threads))
        cv2.setNumThreads(int(threads))
    try:
        store, dev = None, select_device(device)
        if stage == "rerank":
            return _rerank_stage(
                from_checkpoint, dataset, out, rcfg, dev, seed, resume, overwrite,
                init=args["init"],
            )  # fmt: skip
        if not finished:
            _, store = _run(dict(args, dataset=dataset, out=out, best=best, dev=dev), overrides, t0)
        if stage == "retrieval":
            return out / "best.pt"
        rdir = out / RERANK_DIR
        if not finished:  # a new retrieval network: its re-ranker starts afresh
            shutil.rmtree(rdir, ignore_errors=True)
        elif (rdir / "done.json").is_file() and (out / "best.pt").is_file():
            log.info("%s: finished run found, nothing to do (pass overwrite=True to retrain)", out)
            return out / "best.pt"
        resume_stage = (rdir / "last.pt").is_file()
        rbest = _rerank_stage(
            out / RETRIEVAL_BEST, dataset, rdir, rcfg, dev, seed, resume_stage, False, store,
            init=args["init"],
        )  # fmt: skip
        tmp = out / f"best.pt.tmp-{os.getpid()}"
        shutil.copyfile(rbest, tmp)
        os.replace(tmp, out / "best.pt")
        return out / "best.pt"
    finally:
        torch.set_num_threads(old_threads)
        logging.getLogger("evpr").removeHandler(handler)
        logging.getLogger("evpr").setLevel(old_level)
        handler.close()


def _rerank_stage(
    checkpoint: Path,
    dataset: Path,
    out: Path,
    cfg: RerankConfig,
    dev: torch.device,
    seed: int,
    resume: bool,
    overwrite: bool,
    store: InputStore | None = None,
    init: str | None = None,
) -> Path:
    """The re-ranker stage on ``checkpoint`` (imported here: only runs that have it); ``init``:
    the run's ``--init`` file, whose carried re-ranker the stage's fresh heads start from."""
    from evpr.training.rerank.stage import main as stage_main

    return stage_main(
        checkpoint, dataset, out, cfg, dev, resume, overwrite, seed, store,
        None if init is None else Path(init),
    )  # fmt: skip


def _run(a: dict[str, Any], overrides: dict[str, Any], t0: float) -> tuple[Path, InputStore]:
    """The retrieval stage, the body of :func:`main` (``a``: its arguments, ``best``: the name
    of its best checkpoint, ``dev``: the resolved device); returns that checkpoint and the
    inputs it loaded."""
    out: Path = a["out"]
    best_path = out / a.pop("best")
    dev: torch.device = a.pop("dev")
    preset, epochs, seed = a["preset"], a["epochs"], a["seed"]
    max_steps, max_minutes = a["max_steps"], a["max_minutes"]
    args = {k: v for k, v in a.items() if k not in ("dataset", "out")}
    args.update(dataset=str(a["dataset"]), out=str(out))
    m_over, t_over, _ = _split_overrides(overrides)
    last = read_checkpoint(out / "last.pt") if a["resume"] else None
    if last is not None:
        cfg = ModelConfig.from_dict(last["config"])
        tcfg = TrainConfig(**{**last["train"]["config"], **t_over})
    else:
        # one network for both sides when they are one modality (Table II baselines)
        m_over.setdefault("share_branches", a["query_modality"] == a["database_modality"])
        cfg = get_preset(
            preset,
            query_modality=a["query_modality"],
            database_modality=a["database_modality"],
            **m_over,
        )
        tcfg = _new_train_config(preset, a, t_over)
    if epochs is not None:
        tcfg.epochs = int(epochs)
    amp = amp_enabled(dev, tcfg.amp)
    _seed(seed)
    ds = Dataset.open(a["dataset"])
    db_trav = tcfg.database_traverse
    if db_trav not in ds.traverses:
        raise EvprError(f"{ds.root}: no database traverse {db_trav!r} (have {ds.traverses})")
    frame_cfg = FrameConfig(window_us=int(ds.meta.get("window_us", FrameConfig().window_us)))
    sw, sh = ds.sensor
    spec = default_spec(cfg.input_width, cfg.input_height, sw, sh, frame_cfg.to_dict())
    (out / "args.json").write_text(
        json.dumps(
            {"argv": a["argv"] if a["argv"] is not None else sys.argv, "args": args},
            indent=2,
            default=str,
        )
        + "\n"
    )
    (out / "config.json").write_text(
        json.dumps(
            {
                "model": cfg.to_dict(),
                "train": tcfg.to_dict(),
                "preprocess": spec,
                "dataset": str(ds.root),
                "device": str(dev),
                "seed": seed,
            },
            indent=2,
        )
        + "\n"
    )
    log.info(
        "training %s (%s -> %s) on %s, device %s%s",
        cfg.name,
        cfg.query_modality,
        cfg.database_modality,
        ds.root,
        dev,
        ", bf16 autocast" if amp else "",
    )

    store = InputStore(ds, spec, frame_cfg, tcfg.cache_scale, a["cache_dir"])
    triplets = build_triplets(
        ds,
        store,
        cfg.query_modality,
        cfg.database_modality,
        tcfg.positives,
        db_trav,
        "train",
        tcfg.pos_radius_m,
        tcfg.neg_radius_m,
    )
    val = build_eval_split(
        ds,
        store,
        cfg.query_modality,
        cfg.database_modality,
        tcfg.val_split,
        db_trav,
        tcfg.val_max_queries,
        seed,
    )

    model = CrossModalNet(cfg).to(dev)
    trainer = Trainer(model, tcfg, store, triplets, dev, amp, seed)
    if last is not None:
        trainer.load_state(last)
        log.info(
            "resumed from %s at step %d (epoch %d)", out / "last.pt", trainer.step, trainer.epoch
        )
    elif a.get("init"):  # a trained network's branches: no k-means of random features
        info = load_init(model, a["init"])
        conf = json.loads((out / "config.json").read_text())
        (out / "config.json").write_text(json.dumps({**conf, "init": info}, indent=2) + "\n")
    else:
        if a["vgg_weights"]:
            load_vgg16_weights(model.event_branch.backbone, a["vgg_weights"])
            load_vgg16_weights(model.image_branch.backbone, a["vgg_weights"])
        trainer.init_netvlad()

    deadline = t0 + max_minutes * 60.0 if max_minutes else None
    limited = max_steps is not None or max_minutes is not None
    n_epochs = tcfg.epochs if (epochs is not None or not limited) else 10**9
    trainer.progress = _progress_fn(trainer, max_steps, deadline, n_epochs)
    history = trainer.history

    def evaluate_and_save(tag: str) -> float:
        tv = time.monotonic()
        trainer.recalibrate()
        metrics = validate(
            model,
            store,
            val,
            cfg.query_modality,
            cfg.database_modality,
            dev,
            tcfg.rerank_k,
            tcfg.eval_batch_size,
            amp,
            classifier_trained=tcfg.cls_weight > 0,
        )
        metrics.update(
            {
                "epoch": trainer.epoch,
                "step": trainer.step,
                "tag": tag,
                "train_minutes": (time.monotonic() - t0) / 60.0,
                "train_loss": trainer.epoch_loss(),
            }
        )
        score = metrics["mean_hybrid_r1"] if tcfg.select == "hybrid" else metrics["mean_r1"]
        score = float(np.nan_to_num(score, nan=-1.0))
        metrics["score"] = score
        # checkpoints from the first select_from of the run only compete among themselves
        metrics["eligible"] = bool(trainer.progress() >= tcfg.select_from)
        history.append(metrics)
        with (out / "metrics.jsonl").open("a") as f:
            f.write(json.dumps(metrics) + "\n")
        log.info(
            "val %s step %d: mean R@1 retrieval %.3f hybrid %.3f (chance %.3f, distinct top-1 "
            "%.2f) [%.0f s]",
            tag,
            trainer.step,
            metrics["mean_r1"],
            metrics["mean_hybrid_r1"],
            metrics["chance"],
            metrics["top1_distinct"],
            time.monotonic() - tv,
        )
        # select="last": every validation's checkpoint replaces the one before
        newest = [True, trainer.step, len(history)]
        key = newest if tcfg.select == "last" else [metrics["eligible"], score]
        if trainer.best_key is None or key > trainer.best_key:
            trainer.best_score, trainer.best_key = score, key
            save_checkpoint(
                best_path,
                model,
                trainer.epoch,
                metrics,
                preprocess=spec,
                extra={"train": {"config": tcfg.to_dict(), "step": trainer.step}},
            )
            if tcfg.select == "last":
                log.info("latest checkpoint (select=last; val %.3f) -> %s", score, best_path)
            else:
                log.info("new best (%s %.3f) -> %s", tcfg.select, score, best_path)
        save_checkpoint(
            out / "last.pt",
            model,
            trainer.epoch,
            metrics,
            preprocess=spec,
            extra={"train": trainer.state()},
        )
        trainer.val_seconds = time.monotonic() - tv
        return score

    def on_step(step: int) -> None:
        if tcfg.val_every and step % tcfg.val_every == 0:
            evaluate_and_save(f"step{step}")

    if last is None:
        evaluate_and_save("init")
    stop = False
    while trainer.epoch < n_epochs and not stop:
        stop = trainer.run_epoch(max_steps=max_steps, deadline=deadline, on_step=on_step)
        trainer.epoch += 1
        evaluate_and_save(f"epoch{trainer.epoch}")
    (out / "done.json").write_text(
        json.dumps(
            {
                "steps": trainer.step,
                "epochs": trainer.epoch,
                "best_score": trainer.best_score,
                "minutes": (time.monotonic() - t0) / 60.0,
            },
            indent=2,
        )
        + "\n"
    )
    log.info(
        "done: %d steps, %d epochs, best %s %.3f, %.1f min",
        trainer.step,
        trainer.epoch,
        tcfg.select,
        trainer.best_score,
        (time.monotonic() - t0) / 60.0,
    )
    return best_path, store
