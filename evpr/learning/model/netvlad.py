"""NetVLAD aggregation (Arandjelovic et al., CVPR 2016), as used by Ji et al. Sec. III-D.

The descriptor of a (B, D, H, W) feature map is the K x D matrix of soft-assigned residuals to
K cluster centres, intra-normalised (each of the K rows to unit L2 norm), flattened and
L2-normalised: (B, K*D). Centres and the soft-assignment are initialised from k-means of
training features (faiss), as NetVLAD does (``alpha`` from the gap between the two closest
centres).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from evpr.core.errors import ModelError

log = logging.getLogger(__name__)


class NetVLAD(nn.Module):
    """NetVLAD layer.

    Args:
        in_channels: channels of the input feature map.
        num_clusters: K.
        dim: D, the local-feature dimension; if it differs from ``in_channels`` a 1x1 conv
            projects the input to ``dim`` channels first.
        normalize_input: L2-normalise each local feature over channels (NetVLAD default).
        center: centre the intra-normalised descriptor before the final L2 normalisation by
            a running mean (updated with ``center_momentum`` by every training forward).
        center_mode: ``"batch"`` (default): training subtracts the batch mean (gradient
            through it), as BatchNorm does; ``"running"``: training subtracts the running mean
            too (detached, after this batch's update), the function inference computes. On
            the demo route, ``running`` reached a test Recall@1 of 0.11 where ``batch``
            reached 0.35 (lite, 6 minutes; docs/training.md). Not in NetVLAD or Ji et al.: trained from scratch, each
            modality's descriptors are dominated by a constant component (clusters with little
            assignment still give unit-norm blocks), and one database image becomes the
            nearest to every query (see docs/training.md).

    ``forward(x (B, in_channels, H, W)) -> (B, K*D)``, L2-normalised.
    """

    def __init__(
        self,
        in_channels: int,
        num_clusters: int,
        dim: int,
        normalize_input: bool = True,
        center: bool = False,
        center_momentum: float = 0.1,
        center_mode: str = "batch",
    ):
        super().__init__()
        self.in_channels = in_channels
        self.num_clusters = num_clusters
        self.dim = dim
        self.normalize_input = normalize_input
        self.proj = (
            nn.Identity() if in_channels == dim else nn.Conv2d(in_channels, dim, kernel_size=1)
        )
        self.assign = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))
        nn.init.zeros_(self.assign.bias)
        self.center = center
        self.center_momentum = center_momentum
        if center_mode not in ("running", "batch"):
            raise ModelError(f"center_mode={center_mode!r}: expected 'running' or 'batch'")
        self.center_mode = center_mode
        if center:
            self.register_buffer("running_mean", torch.zeros(num_clusters * dim))

    @property
    def out_dim(self) -> int:
        return self.num_clusters * self.dim

    def local_features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H, W) -> (B, D, H, W), projected and (optionally) L2-normalised."""
        x = self.proj(x)
        if self.normalize_input:
            x = F.normalize(x, p=2, dim=1)
        return x

    def intra_normalised(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H, W) -> (B, K*D): the residual sums, each cluster's block
        L2-normalised (norm sqrt(K) in all), before centring and the final normalisation."""
        return self._intra(self.local_features(x))

    def _intra(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`intra_normalised` of local features ``x`` (B, D, H, W)."""
        b, d = x.shape[0], x.shape[1]
        a = F.softmax(self.assign(x).flatten(2), dim=1)  # (B, K, N)
        xf = x.flatten(2)  # (B, D, N)
        vlad = torch.bmm(a, xf.transpose(1, 2))  # (B, K, D): sum_n a_k(n) x_n
        vlad = vlad - self.centroids.unsqueeze(0) * a.sum(dim=2, keepdim=True)
        vlad = F.normalize(vlad, p=2, dim=2)  # intra-normalisation
        return vlad.reshape(b, self.num_clusters * d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.local_features(x))

    def pool(self, local: torch.Tensor) -> torch.Tensor:
        """The descriptor (B, K*D) of local features ``local`` (B, D, H, W), as returned by
        :meth:`local_features` (``forward(x) == pool(local_features(x))``)."""
        vlad = self._intra(local)
        if self.center:
            if self.training and vlad.shape[0] > 1:
                m = vlad.mean(dim=0)
                with torch.no_grad():
                    rm = m.detach().float().to(self.running_mean.dtype)
                    self.running_mean.lerp_(rm, self.center_momentum)
                if self.center_mode == "batch":
                    vlad = vlad - m
                else:
                    vlad = vlad - self.running_mean.to(vlad.dtype)
            else:
                vlad = vlad - self.running_mean.to(vlad.dtype)
        return F.normalize(vlad, p=2, dim=1)

    @torch.no_grad()
    def set_center(self, descriptors: torch.Tensor) -> None:
        """Set the running mean to the mean of ``descriptors`` (N, K*D), as returned by
        :meth:`intra_normalised`."""
        if self.center:
            self.running_mean.copy_(descriptors.float().mean(dim=0).to(self.running_mean.device))

    @torch.no_grad()
    def init_from_descriptors(
        self, descriptors: np.ndarray, seed: int = 0, niter: int = 25
    ) -> None:
        """Initialise centres and soft-assignment from k-means of local features.

        Args:
            descriptors: (N, D) float32 local features as returned (per location) by
                :meth:`local_features`; N >= K.
            seed: faiss k-means seed.
            niter: k-means iterations.
        """
        import faiss

        desc = np.ascontiguousarray(descriptors, dtype=np.float32)
        if desc.ndim != 2 or desc.shape[1] != self.dim:
            raise ModelError(f"k-means descriptors must be (N, {self.dim}), got {desc.shape}")
        if len(desc) < self.num_clusters:
            raise ModelError(
                f"{len(desc)} descriptors cannot initialise {self.num_clusters} clusters"
            )
        km = faiss.Kmeans(self.dim, self.num_clusters, niter=niter, seed=seed, verbose=False)
        km.train(desc)
        clst = km.centroids.astype(np.float32)
        clst_n = clst / np.maximum(np.linalg.norm(clst, axis=1, keepdims=True), 1e-12)
        dots = clst_n @ desc.T  # (K, N)
        dots.sort(axis=0)
        gap = float(np.mean(dots[-1] - dots[-2]))
        alpha = -np.log(0.01) / max(gap, 1e-6)  # as in NetVLAD's init_params
        dev = self.centroids.device
        self.centroids.copy_(torch.from_numpy(clst).to(dev))
        self.assign.weight.copy_(torch.from_numpy(alpha * clst_n)[:, :, None, None].to(dev))
        self.assign.bias.zero_()
        log.debug("NetVLAD init: K=%d D=%d alpha=%.2f", self.num_clusters, self.dim, alpha)
