"""Network configuration: one dataclass, three presets.

``paper`` is the network of Ji et al. (Sec. III-F, "Network Training"): VGG16 up to conv5_3
(512 channels), NetVLAD with K = 64 clusters of D = 512 (a 32768-d descriptor), a 4096-d
classification feature, compact bilinear pooling to m = 1024 and a 3-layer MLP; input 346x260
(the DAVIS346 resolution, Sec. III-F). ``lite`` has the same structure, narrower and smaller, so
that it trains on a laptop CPU in minutes; ``tiny`` is for the tests (seconds).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from evpr.core.errors import ModelError

#: Modalities a branch can take, and their input channels.
MODALITY_CHANNELS = {"event": 1, "rgb": 3, "aps": 3}

#: VGG16 ``features`` up to conv5_3 (torchvision layout: "M" is a 2x2 max-pool).
VGG16_CONV5_3: list[int | str] = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M"]
VGG16_CONV5_3 += [512, 512, 512, "M", 512, 512, 512]


#: What the classification head may read (``ModelConfig.cls_input``).
CLS_INPUTS = ("backbone", "retrieval")
#: Config fields of the re-ranker's trainable part: the classification heads of both branches,
#: the Count Sketch and the MLP (``evpr train --set 'rerank_heads={...}'`` may change them).
RERANKER_FIELDS = frozenset(
    {"cls_input", "cls_channels", "cls_pool", "cls_dim", "cls_normalize", "sketch_dim",
     "sketch_seed", "mlp_hidden", "mlp_init"}
)  # fmt: skip


@dataclass
class ModelConfig:
    """Everything needed to rebuild a :class:`evpr.learning.model.network.CrossModalNet`.

    Attributes:
        name: preset name this config was derived from.
        input_width, input_height: network input size in pixels (both modalities).
        backbone: VGG-style layer list: an int is a 3x3 conv + ReLU with that many output
            channels, ``"M"`` a 2x2 max-pool (torchvision's ``cfg`` notation).
        batch_norm: BatchNorm after every conv of backbone and heads (VGG16-BN style).
        retr_channels: output channels of the three convs of the retrieval head ``f_phi``.
        num_clusters: NetVLAD K.
        vlad_dim: NetVLAD D (the local-feature dimension); descriptor = K * D.
        vlad_center: subtract a running mean from the intra-normalised NetVLAD descriptor
            before its final L2 normalisation (not in the paper; see docs/training.md).
        vlad_center_mode: ``"batch"`` (training subtracts the batch mean) or ``"running"``
            (training subtracts the running mean, as inference does); see ``NetVLAD``.
        cls_input: what the classification head ``f_omega`` reads: ``"backbone"``, the
            backbone maps ``f_theta(I)`` (the paper, Sec. III-E), or ``"retrieval"``, the
            retrieval head's local features (the ``f_phi`` output, projected and L2-normalised
            per location: NetVLAD's input, trained by the triplet loss). ``lite``'s re-ranker
            stage builds its heads on ``"retrieval"``: on two routes they overfitted less
            (train/val near-far AUC 0.72/0.76 against 0.88/0.74) and re-ranked better
            (docs/training.md).
        cls_channels: output channels of the convs of the classification head ``f_omega``
            (the first one has stride 2).
        cls_pool: (h, w) of the adaptive average pool before the fully connected layer.
        cls_dim: classification feature size (paper: 4096).
        cls_normalize: L2-normalise the classification feature (keeps float16 storage safe).
        sketch_dim: Count Sketch size m of compact bilinear pooling (paper: 1024).
        sketch_seed: seed of the fixed Count Sketch hashes and signs.
        mlp_hidden: hidden sizes of the 3-layer similarity MLP (two hidden layers + output).
        mlp_init: ``"trace"``: the MLP starts as a scaled cosine similarity of the two features
            (read off the sketched outer product; see ``Reranker.init_trace_readout``), or
            ``"random"`` (PyTorch's default initialisation).
        query_modality: modality of the query branch (``event_branch``): event, rgb or aps.
        database_modality: modality of the database branch (``image_branch``).
        share_branches: one branch (one set of weights) embeds both sides; only with the same
            modality on both sides: the single-modality baselines of Table II are one network,
            as in NetVLAD.
    """

    name: str = "lite"
    input_width: int = 173
    input_height: int = 130
    backbone: list[int | str] = field(default_factory=list)
    batch_norm: bool = False
    retr_channels: list[int] = field(default_factory=list)
    num_clusters: int = 16
    vlad_dim: int = 64
    vlad_center: bool = False
    vlad_center_mode: str = "batch"
    cls_input: str = "backbone"
    cls_channels: list[int] = field(default_factory=list)
    cls_pool: list[int] = field(default_factory=lambda: [2, 2])
    cls_dim: int = 256
    cls_normalize: bool = True
    sketch_dim: int = 256
    sketch_seed: int = 0
    mlp_hidden: list[int] = field(default_factory=lambda: [128, 32])
    mlp_init: str = "trace"
    query_modality: str = "event"
    database_modality: str = "rgb"
    share_branches: bool = False

    def __post_init__(self) -> None:
        for attr in ("query_modality", "database_modality"):
            v = getattr(self, attr)
            if v not in MODALITY_CHANNELS:
                raise ModelError(f"{attr}={v!r}: expected one of {sorted(MODALITY_CHANNELS)}")
        if self.share_branches and self.query_modality != self.database_modality:
            raise ModelError(
                f"share_branches needs one modality on both sides, got {self.query_modality} "
                f"-> {self.database_modality}"
            )
        if len(self.retr_channels) != 3:
            raise ModelError(f"retr_channels={self.retr_channels}: the paper's f_phi has 3 convs")
        if not self.cls_channels:
            raise ModelError("cls_channels must name at least one conv")
        if len(self.mlp_hidden) != 2:
            raise ModelError(f"mlp_hidden={self.mlp_hidden}: the MLP has 3 layers (2 hidden)")
        if not any(isinstance(c, int) for c in self.backbone):
            raise ModelError(f"backbone={self.backbone}: needs at least one conv")
        if self.input_width < 16 or self.input_height < 16:
            raise ModelError(f"input {self.input_width}x{self.input_height} is too small")
        if self.cls_input not in CLS_INPUTS:
            raise ModelError(f"cls_input={self.cls_input!r}: expected one of {CLS_INPUTS}")
        self.cls_pool = [int(v) for v in self.cls_pool]
        self.backbone = [c if c == "M" else int(c) for c in self.backbone]

    @property
    def retrieval_dim(self) -> int:
        """Size of the retrieval descriptor, K * D."""
        return self.num_clusters * self.vlad_dim

    @property
    def backbone_channels(self) -> int:
        """Channels of the backbone's output feature map."""
        return [c for c in self.backbone if c != "M"][-1]

    @property
    def cls_in_channels(self) -> int:
        """Channels of the classification head's input (``cls_input``)."""
        return self.vlad_dim if self.cls_input == "retrieval" else self.backbone_channels

    @property
    def query_channels(self) -> int:
        return MODALITY_CHANNELS[self.query_modality]

    @property
    def database_channels(self) -> int:
        return MODALITY_CHANNELS[self.database_modality]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys are a :class:`ModelError`."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ModelError(f"unknown model config keys {unknown}")
        return cls(**d)


PRESETS: dict[str, ModelConfig] = {
    # Ji et al., Sec. III-F.
    "paper": ModelConfig(
        name="paper",
        input_width=346,
        input_height=260,
        backbone=list(VGG16_CONV5_3),
        batch_norm=False,
        retr_channels=[512, 512, 512],
        num_clusters=64,
        vlad_dim=512,
        vlad_center=True,
        cls_channels=[512, 256],
        cls_pool=[4, 4],
        cls_dim=4096,
        sketch_dim=1024,
        mlp_hidden=[512, 128],
        # n = 4096 > m = 1024: the trace read-out's collision noise swamps it (initial L_cls
        # ~308 on unit features, 2.95 with PyTorch's init), so the paper's MLP starts random
        mlp_init="random",
    ),
    # Same structure, ~1.5M parameters for two branches, half resolution.
    "lite": ModelConfig(
        name="lite",
        input_width=173,
        input_height=130,
        backbone=[16, "M", 32, "M", 64, 64, "M", 96, 96, "M", 128],
        batch_norm=True,
        retr_channels=[128, 96, 64],
        num_clusters=16,
        vlad_dim=64,
        vlad_center=True,
        cls_channels=[96, 64],
        cls_pool=[2, 2],
        cls_dim=64,  # n < m: the sketch's collision noise ~ sqrt(n / m) (docs/training.md)
        sketch_dim=512,
        mlp_hidden=[128, 32],
    ),
    # For the tests: trains a few steps in seconds.
    "tiny": ModelConfig(
        name="tiny",
        input_width=64,
        input_height=48,
        backbone=[8, "M", 16, "M", 16],
        batch_norm=True,
        retr_channels=[16, 16, 16],
        num_clusters=4,
        vlad_dim=16,
        vlad_center=True,
        cls_channels=[16],
        cls_pool=[2, 2],
        cls_dim=32,
        sketch_dim=32,
        mlp_hidden=[16, 8],
    ),
}


def get_preset(name: str, **overrides: Any) -> ModelConfig:
    """A copy of preset ``name`` with ``overrides`` (ModelConfig field names) applied."""
    if name not in PRESETS:
        raise ModelError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    d = PRESETS[name].to_dict()
    names = set(d)
    bad = sorted(set(overrides) - names)
    if bad:
        raise ModelError(f"unknown model config override(s) {bad}; fields are {sorted(names)}")
    d.update(overrides)
    return ModelConfig.from_dict(d)
