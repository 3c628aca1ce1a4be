"""What :func:`evpr.learning.training.train.main` is asked, checked and resolved.

:class:`TrainRequest` holds main's arguments as given; :func:`resolve` checks them (bad options
fail before anything is written) and resolves ``init`` and ``lr``; :func:`retrieval_options`
gives the retrieval stage's :class:`RetrievalOptions`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import torch

from evpr.core.errors import EvprError, is_int_at_least
from evpr.learning.model.checkpoint import read_checkpoint
from evpr.learning.model.config import get_preset
from evpr.learning.model.init_weights import resolve_init
from evpr.learning.training.config import TrainConfig, train_config
from evpr.learning.training.rerank.config import PREFIX as RERANK_PREFIX
from evpr.learning.training.rerank.config import RerankConfig, rerank_config

#: ``stage``: both stages (retrieval, then the re-ranker on its shortlists), or one of them.
STAGES = ("all", "retrieval", "rerank")
#: Adam's rate when ``init`` is given and ``lr`` is not: fine-tuning a pretrained network at the
#: from-scratch 1e-3 undid part of what it knew (docs/training.md, "Initial weights").
FINETUNE_LR = 1e-4


@dataclass(frozen=True)
class TrainRequest:
    """:func:`main`'s arguments, in its order (``dataset`` and ``out`` as paths);
    ``overrides``: its ``**overrides``. :func:`resolve` gives ``init`` as a path string and
    ``lr`` as the rate a fine-tuning run defaults to."""

    dataset: Path
    out: Path
    preset: str
    max_steps: int | None
    max_minutes: float | None
    epochs: int | None
    device: str
    resume: bool
    positives: str | None
    query_modality: str
    database_modality: str
    seed: int
    optimizer: str | None
    lr: float | None
    overwrite: bool
    cache_dir: str | Path | None
    vgg_weights: str | Path | None
    init: str | Path | None
    threads: int | None
    stage: str
    from_checkpoint: str | Path | None
    argv: list[str] | None
    overrides: Mapping[str, Any]

    def record(self) -> dict[str, Any]:
        """The arguments as ``args.json`` records them: each of :func:`main`'s (paths as
        strings), then the overrides."""
        own = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "overrides"}
        return {
            **{k: str(v) if isinstance(v, Path) else v for k, v in own.items()},
            **self.overrides,
        }


def split_overrides(
    overrides: Mapping[str, Any],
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


def check_limits(max_steps, max_minutes, threads) -> None:
    """``max_steps`` an integer >= 0 (0: no step, the initial network validated and saved:
    zero-shot), ``threads`` one >= 1, ``max_minutes`` > 0 (each None: unset)."""
    for name, v, low in (("max_steps", max_steps, 0), ("threads", threads, 1)):
        if v is not None and not is_int_at_least(v, low):
            raise EvprError(f"{name} must be an integer >= {low}, got {v!r}")
    if max_minutes is not None and not max_minutes > 0:
        raise EvprError(f"max_minutes must be positive, got {max_minutes!r}")


def resolve(req: TrainRequest) -> tuple[TrainRequest, RerankConfig]:
    """Check ``req`` (bad options fail before anything is written); returns it with ``init``
    resolved (a path string) and ``lr`` (:data:`FINETUNE_LR` when fine-tuning with Adam), and
    the re-ranker stage's config (the defaults of the preset it trains)."""
    check_limits(req.max_steps, req.max_minutes, req.threads)
    if req.stage not in STAGES:
        raise EvprError(f"stage={req.stage!r}: expected one of {', '.join(STAGES)}")
    if (req.stage == "rerank") != (req.from_checkpoint is not None):
        raise EvprError("--from CKPT goes with --stage rerank, and --stage rerank needs it")
    if req.init is not None and req.vgg_weights is not None:
        raise EvprError("--init and --vgg-weights both start the branches: give one")
    _, t_over, r_over = split_overrides(req.overrides)
    preset, init, lr = req.preset, req.init, req.lr
    if req.stage == "rerank":  # the stage's defaults are those of the checkpoint's preset
        preset = read_checkpoint(req.from_checkpoint)["config"].get("name", preset)
        if init is not None:  # its carried re-ranker only (the branches are the checkpoint's)
            init = str(resolve_init(init, preset))
    else:
        if init is not None:
            init = str(resolve_init(init, preset))
            if lr is None and req.optimizer != "sgd":
                lr = FINETUNE_LR
        new_train_config(preset, req.positives, req.optimizer, lr, req.epochs, t_over)
    return replace(req, init=init, lr=lr), rerank_config(preset, **r_over)


def retrieval_options(
    req: TrainRequest, best: str, dev: torch.device, t0: float
) -> RetrievalOptions:
    """The retrieval stage's options of a resolved ``req`` (``best``: the name of its best
    checkpoint, ``dev``: the device, ``t0``: when :func:`main` started)."""
    m_over, t_over, _ = split_overrides(req.overrides)
    rec = req.record()
    recorded = {k: v for k, v in rec.items() if k not in ("dataset", "out")}
    recorded.update(dataset=rec["dataset"], out=rec["out"])
    return RetrievalOptions(
        dataset=req.dataset, out=req.out, best=best, device=dev, preset=req.preset,
        seed=req.seed, epochs=req.epochs, max_steps=req.max_steps, max_minutes=req.max_minutes,
        resume=req.resume, positives=req.positives, optimizer=req.optimizer, lr=req.lr,
        query_modality=req.query_modality, database_modality=req.database_modality,
        cache_dir=rec["cache_dir"], vgg_weights=rec["vgg_weights"], init=req.init,
        model_overrides=m_over, train_overrides=t_over, recorded_args=recorded, argv=req.argv,
        t0=t0,
    )  # fmt: skip


def new_train_config(
    preset: str,
    positives: str | None,
    optimizer: str | None,
    lr: float | None,
    epochs: int | None,
    overrides: Mapping[str, Any],
) -> TrainConfig:
    """The training config of a new run: the preset's defaults, :func:`main`'s own options
    (None: the preset's) and the training overrides (``--set``)."""
    return train_config(
        preset, positives=positives, optimizer=optimizer, lr=lr, epochs=epochs, **overrides
    )


@dataclass(frozen=True)
class RetrievalOptions:
    """The retrieval stage's options, as :func:`evpr.learning.training.train.main` resolved them."""

    dataset: Path
    out: Path
    #: the name of the stage's best checkpoint in ``out`` (``best.pt`` or ``retrieval.pt``)
    best: str
    device: torch.device
    preset: str
    seed: int
    epochs: int | None
    max_steps: int | None
    max_minutes: float | None
    resume: bool
    positives: str | None
    optimizer: str | None
    #: the resolved rate (``FINETUNE_LR`` with ``init`` and no ``lr``); None: the preset's
    lr: float | None
    query_modality: str
    database_modality: str
    cache_dir: str | Path | None
    vgg_weights: str | Path | None
    #: the resolved ``init`` file (a string path) or None
    init: str | None
    model_overrides: Mapping[str, Any]
    train_overrides: Mapping[str, Any]
    #: ``args.json``'s ``args``: main's arguments as resolved, overrides, dataset and out
    recorded_args: Mapping[str, Any]
    argv: list[str] | None
    #: ``time.monotonic()`` when main started (``max_minutes`` and the logged minutes count
    #: from it)
    t0: float

    @property
    def limited(self) -> bool:
        """Whether a step or time limit was given."""
        return self.max_steps is not None or self.max_minutes is not None

    @property
    def deadline(self) -> float | None:
        """The ``time.monotonic()`` at which ``max_minutes`` ends the run, or None."""
        return self.t0 + self.max_minutes * 60.0 if self.max_minutes else None

    def minutes(self) -> float:
        """Wall minutes since main started."""
        return (time.monotonic() - self.t0) / 60.0
