"""Options of the re-ranker stage (``RerankConfig``) and their per-preset defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from evpr.confidence.calibrator import OFF_MAP_BUDGET
from evpr.core.errors import EvprError
from evpr.core.scoring import EDGE_WEIGHTS
from evpr.learning.model.config import RERANKER_FIELDS

#: ``evpr train --set rerank_<field>=...`` sets a field of :class:`RerankConfig`.
PREFIX = "rerank_"


@dataclass
class RerankConfig:
    """The re-ranker stage: frozen retrieval, cached backbone features, BCE on shortlists.

    Attributes:
        epochs: passes over the train queries (0: none; the re-ranker the network carries
            is validated, its depth and weights chosen on val, and calibrated: zero-shot).
        max_minutes: wall-time bound of the stage (None: ``epochs`` alone).
        batch_size: train queries per step.
        shortlist_k: shortlist length per query (spans the serving depths, 5-30).
        random_negatives: random database images per query and step, besides its shortlist
            (a minority: the joint training's random negatives).
        views: cached views per input: the evaluation view and ``views - 1`` random crops.
        min_crop: crop side scale of the views (as in the retrieval stage).
        feature_dropout: in training, zero each channel of a cached map with this
            probability (``dropout2d``; 0: none).
        radius_m: a candidate within this distance is the same place (paper: 35 m).
        pos_radius_m: the positives the loss learns from lie within this distance (default
            10 m, the retrieval stage's positive radius; ``radius_m`` or more: all of them);
            candidates between the two are left out of the loss, neither positive nor
            negative.
        listwise_weight: weight of a listwise term added to the BCE: per query, minus the
            log of the softmax mass of its positives among its candidates (0: BCE alone).
        residual_weight: when > 0, the loss is on the fused score ``logit - w * squared
            descriptor distance`` with ``w`` learnt from this start value: the classifier
            learns what the descriptor misses (the val choice then scores the learnt ``w``
            with the grid). 0: on the logit alone (the paper's loss).
        lr, weight_decay: Adam (AdamW-style decoupled decay); warm-up then cosine to
            ``final_lr * lr``.
        warmup_steps, final_lr: see ``lr``.
        fusion: also choose a fused score (logit - w * squared descriptor distance) on val,
            besides the paper's classifier order; the service then uses the chosen weight.
            When the loss is on the fused score (``residual_weight`` > 0), the weights
            offered are 0 (the classifier's order) and those at least ``min_weight_factor``
            times the trained weight: the logit was learnt as a residual over that much
            distance, and a smaller weight trusts it further than its training did.
        min_weight_factor: see ``fusion``: 1 offers the trained (learnt) weight and the grid's
            above it; the default 4 offers the grid's from 4x the trained weight up (32 for
            the default 8). Val lies next to the train places, where the classifier is more
            reliable than on the rest of a route: on 11 of 12 networks scored, test's best
            weight was at or above val's, and val's choices below 4x lost up to 0.04 on test
            (docs/training.md, "The fused weight").
        edge_weights: the edge check's weights offered on val with the fused weight
            (:data:`evpr.core.scoring.EDGE_WEIGHTS`, descriptor-distance units per pixel of edge
            cost; 0 always offered; ``[0]`` turns the check off). Only an event-to-image
            model has it (:mod:`evpr.events.edges`; docs/training.md, "The edge check").
        val_every: validate every this many epochs (and after the last).
        select: which epoch the stage keeps: ``"last"`` (default), the final one, with the
            depth and weight chosen on val for it; or ``"val"``, the one whose val gain
            averaged over ``select_window`` validations is the highest. On two routes, two
            runs each, the val-chosen epoch gained less on test than the last one (+0.01,
            +0.01, 0.00, -0.05 against +0.03, +0.03, +0.03, +0.06; docs/training.md): with 30
            places a traverse, choosing the epoch too is one more way to fit val's noise.
        select_window: with ``select="val"``, the epoch kept is the one whose val gain
            averaged over it and the ``select_window - 1`` validations before it is the
            highest (1: its gain alone).
        val_split: the split the choice is made on (``val``; another only for experiments on
            a route whose val stretch is too short, like the tests' tiny one).
        calib_batches: batches of cached train features over which the heads' BatchNorm
            statistics are recomputed before each validation (precise BN; 0: momentum).
        max_memory_gib: feature caches larger than this are memory-mapped from the stage
            directory.
        batch_embed: batch size of the feature extraction.
        heads: model config overrides of the classification heads and the re-ranker
            (:data:`evpr.learning.model.config.RERANKER_FIELDS`, e.g. ``{"cls_pool": [4, 4]}``): those
            modules are built anew (freshly initialised) to that shape, unless the checkpoint's
            already have it; the rest of the network is the checkpoint's. Empty (default): the
            checkpoint's heads, trained on.
        train_heads: train the classification heads with the MLP (False: the MLP alone, on
            the checkpoint's classification features).
        target_precision: the precision the fix thresholds of ``p_correct`` are chosen for on
            val (:mod:`evpr.confidence`; docs/confidence.md), in (0.5, 1].
        off_map_budget: the most of val's off-map examples a sequence calibrator's fix
            threshold may let through, in [0, 1) (None: no bound; docs/confidence.md, "The
            off-map budget").
    """

    epochs: int = 30
    max_minutes: float | None = None
    batch_size: int = 32
    shortlist_k: int = 30
    random_negatives: int = 4
    views: int = 4
    min_crop: float = 0.8
    feature_dropout: float = 0.0
    radius_m: float = 35.0
    pos_radius_m: float | None = 10.0
    listwise_weight: float = 1.0
    residual_weight: float = 8.0
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    final_lr: float = 0.02
    fusion: bool = True
    min_weight_factor: float = 4.0
    edge_weights: tuple[float, ...] = EDGE_WEIGHTS
    val_every: int = 1
    val_split: str = "val"
    select: str = "last"
    select_window: int = 3
    calib_batches: int = 8
    max_memory_gib: float = 2.0
    batch_embed: int = 64
    heads: dict[str, Any] = dataclasses.field(default_factory=dict)
    train_heads: bool = True
    target_precision: float = 0.99
    off_map_budget: float | None = OFF_MAP_BUDGET

    def __post_init__(self) -> None:
        tp = self.target_precision
        if not isinstance(tp, (int, float)) or isinstance(tp, bool) or not 0.5 < tp <= 1:
            raise EvprError(f"rerank target_precision must be a number in (0.5, 1], got {tp!r}")
        ob = self.off_map_budget
        if ob is not None and (
            not isinstance(ob, (int, float)) or isinstance(ob, bool) or not 0 <= ob < 1
        ):
            raise EvprError(f"rerank off_map_budget must be a number in [0, 1) or null, got {ob!r}")
        for name in (
            "epochs", "batch_size", "shortlist_k", "views", "val_every", "batch_embed",
            "select_window",
        ):  # fmt: skip
            v, low = getattr(self, name), 0 if name == "epochs" else 1
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise EvprError(f"rerank {name} must be an integer >= {low}, got {v!r}")
        if not isinstance(self.random_negatives, int) or self.random_negatives < 0:
            raise EvprError(f"rerank random_negatives must be >= 0, got {self.random_negatives!r}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise EvprError(f"rerank max_minutes must be positive, got {self.max_minutes!r}")
        if not isinstance(self.heads, dict) or set(self.heads) - RERANKER_FIELDS:
            bad = sorted(set(self.heads) - RERANKER_FIELDS) if isinstance(self.heads, dict) else []
            raise EvprError(
                f"rerank heads must be a dict of {sorted(RERANKER_FIELDS)}, got {self.heads!r}"
                + (f" ({bad} cannot change)" if bad else "")
            )
        if not self.residual_weight >= 0 or not self.listwise_weight >= 0:
            raise EvprError("rerank residual_weight and listwise_weight must be >= 0")
        if self.pos_radius_m is not None and not self.pos_radius_m > 0:
            raise EvprError(f"rerank pos_radius_m must be positive, got {self.pos_radius_m!r}")
        if not self.min_weight_factor >= 1.0:
            raise EvprError(
                f"rerank min_weight_factor must be >= 1, got {self.min_weight_factor!r}"
            )
        if not self.lr > 0:
            raise EvprError(f"rerank lr must be positive, got {self.lr!r}")
        if not self.radius_m > 0:
            raise EvprError(f"rerank radius_m must be positive, got {self.radius_m!r}")
        if self.select not in ("last", "val"):
            raise EvprError(f"rerank select={self.select!r}: expected 'last' or 'val'")
        if self.val_split not in ("train", "val", "test"):
            raise EvprError(f"rerank val_split={self.val_split!r}: expected train, val or test")
        if not 0.0 <= self.feature_dropout < 1.0:
            raise EvprError(
                f"rerank feature_dropout must be in [0, 1), got {self.feature_dropout!r}"
            )
        ew = self.edge_weights
        if isinstance(ew, (int, float)) and not isinstance(ew, bool):
            ew = (ew,)
        if not isinstance(ew, (list, tuple)) or not ew:
            raise EvprError(f"rerank edge_weights must be a list of numbers >= 0, got {ew!r}")
        if not all(isinstance(e, (int, float)) and not isinstance(e, bool) and e >= 0 for e in ew):
            raise EvprError(f"rerank edge_weights must be numbers >= 0, got {ew!r}")
        self.edge_weights = tuple(sorted({0.0, *(float(e) for e in ew)}))
        if not 0.1 <= self.min_crop <= 1.0:
            raise EvprError(f"rerank min_crop must be in [0.1, 1], got {self.min_crop!r}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["edge_weights"] = list(self.edge_weights)
        return d

    @classmethod
    def fields(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}


#: Per-preset defaults (the stage's epochs take seconds each for ``lite`` on a CPU).
RERANK_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {"batch_size": 16, "views": 2, "epochs": 20, "batch_embed": 16},
    # heads on the retrieval head's local features: less overfitting (docs/training.md)
    "lite": {"heads": {"cls_input": "retrieval"}},
    "tiny": {"epochs": 6, "batch_size": 8, "shortlist_k": 10, "views": 2, "calib_batches": 2},
}


def rerank_config(preset: str, **options: Any) -> RerankConfig:
    """The preset's stage defaults with ``options`` (field names, None ignored) applied;
    ``heads`` is merged into the preset's (``{"cls_input": "backbone"}`` undoes ``lite``'s)."""
    d = dict(RERANK_DEFAULTS.get(preset, {}))
    given = {k: v for k, v in options.items() if v is not None}
    if isinstance(given.get("heads"), dict):  # merged into the preset's heads, not instead
        given["heads"] = {**d.get("heads", {}), **given["heads"]}
    d.update(given)
    bad = sorted(set(d) - RerankConfig.fields())
    if bad:
        raise EvprError(
            f"unknown re-ranker stage option(s) {bad}; fields are {sorted(RerankConfig.fields())}"
        )
    return RerankConfig(**d)
