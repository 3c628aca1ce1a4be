"""The two-branch cross-modal network (Ji et al., Sec. III, Fig. 2).

Each branch is ``E_img`` or ``E_event``: a backbone f_theta shared by a retrieval head
(f_phi + NetVLAD) and a classification head (f_omega + FC). The query branch (``event_branch``)
takes the query modality (event frames in the paper), the database branch (``image_branch``)
the database modality (RGB images); with both set to the same modality the same code trains
the single-modality baselines of Table II. The re-ranker fuses a query and a database
classification feature by compact bilinear pooling and scores them with an MLP.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from evpr.learning.model.backbone import VGGBackbone
from evpr.learning.model.cbp import Reranker
from evpr.learning.model.config import MODALITY_CHANNELS, ModelConfig
from evpr.learning.model.heads import ClassificationHead, RetrievalHead


@torch.no_grad()
def calibrate_batchnorm(module: nn.Module, inputs: list[torch.Tensor]) -> None:
    """Set the BatchNorm running statistics of ``module`` to the cumulative statistics of its
    train-mode passes over ``inputs`` (a list of batches); restores the previous mode."""
    bns = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns:
        return
    was = module.training
    moms = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average over the calibration batches
    module.train()
    for x in inputs:
        module(x)
    for m, mom in zip(bns, moms, strict=True):
        m.momentum = mom
    module.train(was)


class Branch(nn.Module):
    """Backbone + retrieval head + classification head for one modality.

    ``forward(x (B, C, H, W)) -> (retr (B, K*D) L2-normed, cls (B, cls_dim))``.
    """

    def __init__(self, config: ModelConfig, in_channels: int):
        super().__init__()
        self.in_channels = in_channels
        self.backbone = VGGBackbone(in_channels, config.backbone, config.batch_norm)
        c = self.backbone.out_channels
        self.retrieval = RetrievalHead(
            c,
            config.retr_channels,
            config.num_clusters,
            config.vlad_dim,
            config.batch_norm,
            config.vlad_center,
            config.vlad_center_mode,
        )
        self.cls_input = config.cls_input
        self.classification = ClassificationHead(
            config.cls_in_channels,
            config.cls_channels,
            config.cls_pool,
            config.cls_dim,
            config.batch_norm,
            config.cls_normalize,
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        desc, head_in = self.heads_from_backbone(self.backbone(x))
        return desc, self.classification(head_in)

    def heads_from_backbone(
        self, feat: torch.Tensor, descriptor: bool = True
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """Backbone maps (B, C, h, w) -> (retrieval descriptor (B, K*D), or None without
        ``descriptor``; the classification head's input: ``feat`` itself, or the retrieval
        head's local features (B, D, h, w) with ``cls_input = "retrieval"``)."""
        if self.cls_input == "backbone":
            return (self.retrieval(feat) if descriptor else None), feat
        if not descriptor:
            return None, self.retrieval.local_features(feat)
        return self.retrieval.forward_with_local(feat)

    @torch.no_grad()
    def local_features(self, x: torch.Tensor) -> torch.Tensor:
        """NetVLAD's local features of ``x``, flattened: (B*h*w, D) (for k-means init)."""
        f = self.retrieval.local_features(self.backbone(x))
        return f.permute(0, 2, 3, 1).reshape(-1, f.shape[1])

    def calibrate_batchnorm(self, inputs: list[torch.Tensor]) -> None:
        """Set BatchNorm running statistics to the (cumulative) statistics of ``inputs``.

        Without it, eval-mode features of a fresh network (running mean 0, var 1) differ from
        the batch-normalised features training sees, and NetVLAD's k-means initialisation would
        be fitted to the wrong distribution.
        """
        calibrate_batchnorm(self, inputs)

    @torch.no_grad()
    def recalibrate(self, inputs: list[torch.Tensor]) -> None:
        """Precise statistics: BatchNorm running statistics and the NetVLAD running mean set
        to their values over ``inputs`` (a list of batches), instead of the momentum averages
        of the last few training batches. Restores the previous mode.

        With 8 anchors a batch, the momentum averages are noisy enough that the eval-mode
        network changed visibly between validations at a tiny learning rate (val Recall@1 0.60
        -> 0.43 over the last 140 steps of a cosine schedule); see docs/training.md.
        """
        self.calibrate_batchnorm(inputs)
        self._set_vlad_center(inputs)

    @torch.no_grad()
    def _set_vlad_center(self, inputs: list[torch.Tensor]) -> None:
        """NetVLAD's running mean = the mean eval-mode descriptor of ``inputs`` (if it centres)."""
        nv = self.retrieval.netvlad
        if nv.center:
            was = self.training
            self.eval()
            vl = [nv.intra_normalised(self.retrieval.convs(self.backbone(x))) for x in inputs]
            nv.set_center(torch.cat(vl))
            self.train(was)

    @torch.no_grad()
    def init_netvlad(
        self, inputs: list[torch.Tensor], max_descriptors: int = 50_000, seed: int = 0
    ) -> None:
        """Initialise NetVLAD centres from k-means of local features of ``inputs`` batches.

        BatchNorm statistics are first calibrated on ``inputs``; the features are then taken in
        eval mode, as the mining cache and inference see them. Restores the previous mode.
        """
        self.calibrate_batchnorm(inputs)
        was = self.training
        self.eval()
        desc = np.concatenate([self.local_features(x).float().cpu().numpy() for x in inputs])
        self.train(was)
        rng = np.random.default_rng(seed)
        if len(desc) > max_descriptors:
            desc = desc[rng.choice(len(desc), max_descriptors, replace=False)]
        nv = self.retrieval.netvlad
        nv.init_from_descriptors(desc, seed=seed)
        self._set_vlad_center(inputs)  # BatchNorm is calibrated above; k-means does not touch it


class CrossModalNet(nn.Module):
    """The full network: ``event_branch`` (query), ``image_branch`` (database), ``reranker``.

    With ``config.share_branches`` the two names are one module (one set of weights).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.event_branch = Branch(config, MODALITY_CHANNELS[config.query_modality])
        if config.share_branches:  # one network for both sides (single-modality baselines)
            self.image_branch = self.event_branch
        else:
            self.image_branch = Branch(config, MODALITY_CHANNELS[config.database_modality])
        self.reranker = Reranker(
            config.cls_dim,
            config.sketch_dim,
            config.mlp_hidden,
            seed=config.sketch_seed,
            init=config.mlp_init,
        )

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def forward(
        self, query: torch.Tensor, database: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Embed a batch of (query, database) pairs and score them.

        Returns:
            (q_retr, q_cls, d_retr, d_cls, logits (B,)).
        """
        q_retr, q_cls = self.event_branch(query)
        d_retr, d_cls = self.image_branch(database)
        return q_retr, q_cls, d_retr, d_cls, self.reranker.pair(q_cls, d_cls)
