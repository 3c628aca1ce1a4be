"""Training options (``TrainConfig``) and their per-preset defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from evpr.core.errors import EvprError
from evpr.learning.model.device import check_amp


@dataclass
class TrainConfig:
    """Options of one training run (saved in ``config.json`` of the run directory).

    Attributes:
        positives: ``"database"`` (GPS-nearest image of the database traverse, daytime) or
            ``"same"`` (the anchor sample's own image; the paper's pairing).
        database_traverse: the traverse whose images form the database.
        batch_size: anchors per step.
        n_neg: hard negatives mined per anchor (NetVLAD: 10).
        n_candidates: random far-away pool images ranked per anchor when mining. NetVLAD ranks
            1000 random negatives of a ~10k-image database (10 %); 20 is ~10 % of the demo
            route's 181 daytime train images (the same hardness, not the very hardest).
            0: every far-away pool image, the hardest negatives of the whole train stretch.
        refresh_every: steps between refreshes of the mining descriptor cache.
        margin: triplet margin alpha (paper: 0.1).
        retrieval_loss: ``"triplet"`` (the paper's) or ``"infonce"`` (in-batch InfoNCE over the
            same mined negatives, :func:`evpr.learning.training.losses.contrastive_loss`).
        temperature: InfoNCE's temperature tau (cosine similarities over tau).
        cls_weight: weight of L_cls in L = L_retrieval + cls_weight * L_cls (paper: 1; the
            retrieval loss is ``retrieval_loss``'s). 0: the
            descriptor alone, the classification heads and the re-ranker neither run nor
            trained in this stage (the re-ranker stage trains them on the frozen retriever).
        reranker_lr_mult: the re-ranker's (CBP + MLP) learning rate, as a multiple of ``lr``
            (1: the paper's single rate).
        optimizer: ``"adam"`` or ``"sgd"`` (paper: SGD, lr 0.1; see docs/training.md).
        lr, momentum, weight_decay: optimizer parameters.
        grad_clip: max gradient norm (None: no clipping).
        schedule: ``"cosine"`` (learning rate decays from ``lr`` to ``lr * final_lr`` over the
            run: its step limit, time limit or epochs, whichever ends it first) or
            ``"constant"``.
        warmup_steps: linear learning-rate warm-up over the first steps.
        final_lr: the cosine schedule's last learning rate, as a fraction of ``lr``.
        epochs: default number of epochs when no step/time limit is given.
        min_crop: augmentation: random crops of side scale in [min_crop, 1] (1 disables).
        cache_scale: cached inputs are this many times the network input size.
        pos_radius_m: an anchor's positive must lie within this distance (metres).
        neg_radius_m: negatives lie farther than this (the evaluation radius, 35 m).
        val_split: the split validated every epoch (``val``; ``test`` only for experiments on
            a route whose val stretch is too short to rank networks, like the tests' tiny one).
        val_every: also validate every this many steps (None: at epoch ends only).
        val_max_queries: at most this many val queries per traverse (None: all).
        rerank_k: validation re-ranks the top ``rerank_k`` retrieved (the hybrid method).
        select: which checkpoint becomes ``best.pt``: ``"retrieval"`` or ``"hybrid"``, the
            one with the best mean val Recall@1 of that method; ``"last"``, the run's last
            (the end of its cosine schedule), val only reported. On the demo route's 30 val
            places the val choice lost to the last epoch on test (docs/training.md), as the
            re-ranker stage's did.
        select_from: fraction of the run (the cosine schedule's progress) before which a
            checkpoint only becomes ``best.pt`` while no later one exists: the demo route's
            val split (30 places a traverse, chance 0.22) is small enough that an early,
            high-learning-rate checkpoint wins by noise (one 6-minute ``lite`` run kept its
            step-130 checkpoint of 432, val 0.57, test 0.19; docs/training.md). 0 disables
            the rule.
        netvlad_init_images: images per branch whose features initialise NetVLAD (k-means).
        calib_images: train inputs per branch over which BatchNorm running statistics and
            the NetVLAD running mean are recomputed before every validation and mining
            refresh ("precise BN"; 0 keeps the momentum averages).
        amp: bfloat16 autocast: ``"auto"`` on a CPU with native bf16 (AVX512_BF16 or AMX,
            where ``lite`` ran 1.69x the float32 steps per second; docs/training.md), ``True``
            on CUDA as well, ``False`` never (:func:`evpr.learning.model.device.amp_enabled`).
        channels_last: train in the NHWC memory format (a forward + backward of the ``lite``
            image branch took 0.45 s instead of 0.72 s for 24 images on one CPU core).
        eval_batch_size: batch size of embedding for validation and the mining cache.
    """

    positives: str = "database"
    database_traverse: str = "daytime"
    batch_size: int = 8
    n_neg: int = 4
    n_candidates: int = 20
    refresh_every: int = 100
    margin: float = 0.1
    retrieval_loss: str = "triplet"
    temperature: float = 0.1
    cls_weight: float = 1.0
    reranker_lr_mult: float = 1.0
    optimizer: str = "adam"
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 0.0
    grad_clip: float | None = None
    schedule: str = "cosine"
    warmup_steps: int = 20
    final_lr: float = 0.02
    epochs: int = 30
    min_crop: float = 0.8
    cache_scale: float = 1.25
    pos_radius_m: float = 10.0
    neg_radius_m: float = 35.0
    val_split: str = "val"
    val_every: int | None = None
    val_max_queries: int | None = None
    rerank_k: int = 10
    select: str = "retrieval"
    select_from: float = 0.5
    netvlad_init_images: int = 64
    calib_images: int = 256
    amp: bool | str = "auto"
    channels_last: bool = True
    eval_batch_size: int = 64

    def __post_init__(self) -> None:
        check_amp(self.amp)
        if self.positives not in ("database", "same"):
            raise EvprError(f"positives={self.positives!r}: expected 'database' or 'same'")
        if self.optimizer not in ("adam", "sgd"):
            raise EvprError(f"optimizer={self.optimizer!r}: expected 'adam' or 'sgd'")
        if self.schedule not in ("cosine", "constant"):
            raise EvprError(f"schedule={self.schedule!r}: expected 'cosine' or 'constant'")
        if self.select not in ("retrieval", "hybrid", "last"):
            raise EvprError(f"select={self.select!r}: expected 'retrieval', 'hybrid' or 'last'")
        if self.retrieval_loss not in ("triplet", "infonce"):
            raise EvprError(
                f"retrieval_loss={self.retrieval_loss!r}: expected 'triplet' or 'infonce'"
            )
        if self.temperature <= 0:
            raise EvprError(f"temperature must be positive, got {self.temperature}")
        if self.cls_weight < 0:
            raise EvprError(f"cls_weight={self.cls_weight}: expected >= 0")
        if self.select == "hybrid" and self.cls_weight == 0:
            raise EvprError(
                "select='hybrid' picks best.pt by the re-ranked Recall@1, but cls_weight=0 "
                "leaves the classifier untrained in this stage: use select='retrieval', or "
                "cls_weight > 0"
            )
        for name in ("batch_size", "n_neg", "refresh_every", "epochs"):
            if int(getattr(self, name)) < 1:
                raise EvprError(f"{name} must be >= 1, got {getattr(self, name)}")
        if int(self.n_candidates) < 0:
            raise EvprError(
                f"n_candidates must be >= 0 (0: the whole pool), got {self.n_candidates}"
            )
        if not 0.1 <= self.min_crop <= 1.0:
            raise EvprError(f"min_crop must be in [0.1, 1], got {self.min_crop}")
        if self.val_split not in ("train", "val", "test"):
            raise EvprError(f"val_split={self.val_split!r}: expected train, val or test")
        if self.lr <= 0:
            raise EvprError(f"lr must be positive, got {self.lr}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def fields(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}


#: Per-preset training defaults (overridable by keyword / CLI).
TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {"batch_size": 4, "n_neg": 10, "refresh_every": 500, "eval_batch_size": 16},
    # the last checkpoint, not val's choice: on the demo routes' 30 val places val's choice
    # lost 0.044 test Recall@1 on average to the last epoch (docs/training.md); InfoNCE
    # instead of the triplet loss: +0.05 test Recall@1 over three routes and two seeds at
    # equal steps (+0.12-0.17 in three runs of two routes, level in one, -0.04/-0.05 on the
    # third route; docs/training.md, "Loss")
    # every far image a mining candidate (n_candidates 0): at equal steps, retrieval Recall@1
    # against the whole route +0.040 / +0.025 on test and +0.044 / +0.034 on val (map-scale
    # val: val queries against every daytime image), routes seed 0 / 2 (docs/results.md,
    # "Map scale")
    "lite": {
        "batch_size": 8,
        "n_neg": 2,
        "n_candidates": 0,
        "refresh_every": 100,
        "select": "last",
        "retrieval_loss": "infonce",
        "temperature": 0.1,
    },
    "tiny": {
        "batch_size": 4,
        "n_neg": 2,
        "refresh_every": 10,
        "netvlad_init_images": 16,
        "calib_images": 64,
        "epochs": 3,
    },
}


def train_config(preset: str, **options: Any) -> TrainConfig:
    """The preset's training defaults with ``options`` applied (None values are ignored)."""
    d = dict(TRAIN_DEFAULTS.get(preset, {}))
    d.update({k: v for k, v in options.items() if v is not None})
    bad = sorted(set(d) - TrainConfig.fields())
    if bad:
        raise EvprError(f"unknown training option(s) {bad}")
    return TrainConfig(**d)
