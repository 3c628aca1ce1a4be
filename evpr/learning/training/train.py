"""``evpr train``: the training stage (Ji et al., Sec. III-D..F).

Each step: a batch of anchors (query-modality inputs of train samples, every traverse) goes
through the query branch; for each anchor NetVLAD-style hard negatives are mined from the
descriptor cache (:mod:`evpr.learning.training.mining`); its positive and negatives go through the
database branch; ``L = L_triplet + L_cls`` (:mod:`evpr.learning.training.losses`). Every epoch (and when
a step or time limit stops the run) the val split is evaluated (Recall@N, retrieval and
re-ranked) and the best checkpoint kept as ``RUN_DIR/best.pt``.

Run directory: ``train.log``, ``args.json`` (argv and arguments), ``config.json`` (resolved
model + training config), ``metrics.jsonl`` (one line per validation), ``best.pt``,
``last.pt`` (with optimizer state, for ``--resume``), ``done.json`` when finished.

:func:`main` checks and resolves its arguments (:mod:`evpr.learning.training.options`), then runs the
retrieval stage (:class:`evpr.learning.training.retrieval.RetrievalStage`) and the re-ranker stage
(:mod:`evpr.learning.training.rerank.stage`).
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from evpr.core.atomic import atomic_path
from evpr.learning.model.device import select_device
from evpr.learning.training.data import InputStore
from evpr.learning.training.options import (
    FINETUNE_LR,
    STAGES,
    TrainRequest,
    resolve,
    retrieval_options,
)
from evpr.learning.training.rerank.config import RerankConfig
from evpr.learning.training.retrieval import RetrievalStage
from evpr.learning.training.rundir import prepare_stage_dir

log = logging.getLogger(__name__)

#: The module's public names (``FINETUNE_LR`` and ``STAGES`` live in :mod:`.options`).
__all__ = ["FINETUNE_LR", "RERANK_DIR", "RETRIEVAL_BEST", "RUN_FILES", "STAGES", "main"]

RUN_FILES = ("best.pt", "last.pt", "metrics.jsonl", "train.log", "config.json", "args.json")
#: With ``stage="all"`` the retrieval stage's best checkpoint; ``best.pt`` is the final network.
RETRIEVAL_BEST = "retrieval.pt"
#: The re-ranker stage's directory inside RUN_DIR.
RERANK_DIR = "rerank"
_FINISHED = "%s: finished run found, nothing to do (pass overwrite=True to retrain)"


def _attach_log(out: Path) -> tuple[logging.Handler, int]:
    """``out/train.log`` on the package logger (INFO and up); returns it and the old level."""
    root = logging.getLogger("evpr")
    h = logging.FileHandler(out / "train.log")
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    h.setLevel(logging.INFO)
    old = root.level
    if root.getEffectiveLevel() > logging.INFO:
        root.setLevel(logging.INFO)
    root.addHandler(h)
    return h, old


@contextmanager
def _run_context(out: Path, threads: int | None) -> Iterator[None]:
    """``out/train.log`` attached to the package logger and ``threads`` CPU threads for torch
    and OpenCV for the run; the handler, log level and torch's threads restored after."""
    handler, old_level = _attach_log(out)
    old_threads = torch.get_num_threads()
    if threads:
        import cv2

        torch.set_num_threads(int(threads))
        cv2.setNumThreads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        logging.getLogger("evpr").removeHandler(handler)
        logging.getLogger("evpr").setLevel(old_level)
        handler.close()


def _prepare_out(out: Path, resume: bool, overwrite: bool, best: str = "best.pt") -> bool:
    """Returns True when a finished retrieval stage is already there (its ``best`` and
    ``done.json``): nothing is to be done for it. ``overwrite`` also discards the re-ranker
    stage."""
    files = (*RUN_FILES, RETRIEVAL_BEST)
    return prepare_stage_dir(out, resume, overwrite, files, best, "run", (RERANK_DIR,))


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
    (:mod:`evpr.learning.training.rerank.stage`, in ``out/rerank/``), and writes the result as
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
            preset's shipped weights (:mod:`evpr.learning.model.init_weights`); NetVLAD's k-means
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
            :class:`evpr.learning.training.rerank.config.RerankConfig`).
    """
    t0 = time.monotonic()
    req, rcfg = resolve(
        TrainRequest(
            dataset=Path(dataset), out=Path(out), preset=preset, max_steps=max_steps,
            max_minutes=max_minutes, epochs=epochs, device=device, resume=resume,
            positives=positives, query_modality=query_modality,
            database_modality=database_modality, seed=seed, optimizer=optimizer, lr=lr,
            overwrite=overwrite, cache_dir=cache_dir, vgg_weights=vgg_weights, init=init,
            threads=threads, stage=stage, from_checkpoint=from_checkpoint, argv=argv,
            overrides=overrides,
        )
    )  # fmt: skip
    out = req.out
    best = RETRIEVAL_BEST if stage == "all" else "best.pt"
    # with both stages, --resume of a run whose retrieval stage finished resumes the re-ranker
    done = stage == "all" and (out / "done.json").is_file() and (out / best).is_file()
    finished = stage == "rerank" or _prepare_out(out, resume and not done, overwrite, best)
    if finished and stage == "retrieval":
        log.info(_FINISHED, out)
        return out / "best.pt"
    out.mkdir(parents=True, exist_ok=True)
    with _run_context(out, threads):
        dev = select_device(device)
        if stage == "rerank":
            return _rerank_stage(
                req.from_checkpoint, req.dataset, out, rcfg, dev, seed, resume, overwrite,
                init=req.init,
            )  # fmt: skip
        store = None
        if not finished:
            _, store = RetrievalStage(retrieval_options(req, best, dev, t0)).run()
        if stage == "retrieval":
            return out / "best.pt"
        return _rerank_after_retrieval(req, rcfg, dev, not finished, store)


def _rerank_after_retrieval(
    req: TrainRequest,
    rcfg: RerankConfig,
    dev: torch.device,
    retrained: bool,
    store: InputStore | None,
) -> Path:
    """``stage="all"``'s re-ranker stage, in ``OUT/rerank`` on ``OUT/retrieval.pt``; its
    network becomes ``OUT/best.pt``. ``retrained``: this call trained the retrieval network
    (its re-ranker starts afresh); ``store``: the inputs it loaded (None: not run)."""
    out = req.out
    rdir = out / RERANK_DIR
    if retrained:
        shutil.rmtree(rdir, ignore_errors=True)
    elif (rdir / "done.json").is_file() and (out / "best.pt").is_file():
        log.info(_FINISHED, out)
        return out / "best.pt"
    resume_stage = (rdir / "last.pt").is_file()
    rbest = _rerank_stage(
        out / RETRIEVAL_BEST, req.dataset, rdir, rcfg, dev, req.seed, resume_stage, False, store,
        init=req.init,
    )  # fmt: skip
    with atomic_path(out / "best.pt") as tmp:
        shutil.copyfile(rbest, tmp)
    return out / "best.pt"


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
    from evpr.learning.training.rerank.stage import main as stage_main

    return stage_main(
        checkpoint, dataset, out, cfg, dev, resume, overwrite, seed, store,
        None if init is None else Path(init),
    )  # fmt: skip
