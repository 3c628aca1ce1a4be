"""The two heads on each backbone (Ji et al., Sec. III-D / III-E).

- Retrieval head ``E_retr``: three conv layers ``f_phi`` then NetVLAD -> (B, K*D), L2-normed.
- Classification head ``E_cls``: conv layers ``f_omega`` then a fully connected layer ->
  (B, cls_dim) ("the difference is that E_cls has a fully connected layer following the CNNs").
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from evpr.learning.model.netvlad import NetVLAD


def _conv(c_in: int, c_out: int, batch_norm: bool, relu: bool = True, stride: int = 1):
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1, stride=stride)]
    if batch_norm:
        layers.append(nn.BatchNorm2d(c_out))
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return layers


class RetrievalHead(nn.Module):
    """``f_phi`` (3 convs, the last without ReLU) + NetVLAD.

    ``forward(F (B, in_channels, h, w)) -> (B, K*D)`` L2-normalised.
    """

    def __init__(
        self,
        in_channels: int,
        channels: list[int],
        num_clusters: int,
        dim: int,
        batch_norm: bool = False,
        center: bool = False,
        center_mode: str = "batch",
    ):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, v in enumerate(channels):
            last = i == len(channels) - 1
            layers += _conv(c, v, batch_norm and not last, relu=not last)
            c = v
        self.convs = nn.Sequential(*layers)
        self.netvlad = NetVLAD(c, num_clusters, dim, center=center, center_mode=center_mode)

    def local_features(self, feat: torch.Tensor) -> torch.Tensor:
        """Backbone features -> NetVLAD's normalised local features (B, D, h, w)."""
        return self.netvlad.local_features(self.convs(feat))

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.netvlad(self.convs(feat))

    def forward_with_local(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(forward(feat), local_features(feat))`` in one pass: (B, K*D), (B, D, h, w)."""
        local = self.local_features(feat)
        return self.netvlad.pool(local), local


class ClassificationHead(nn.Module):
    """``f_omega``: convs (the first with stride 2), adaptive average pool to ``pool``, FC.

    ``forward(F (B, in_channels, h, w)) -> (B, out_dim)`` (L2-normalised if ``normalize``).
    """

    def __init__(
        self,
        in_channels: int,
        channels: list[int],
        pool: list[int],
        out_dim: int,
        batch_norm: bool = False,
        normalize: bool = True,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, v in enumerate(channels):
            layers += _conv(c, v, batch_norm, relu=True, stride=2 if i == 0 else 1)
            c = v
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d((int(pool[0]), int(pool[1])))
        self.fc = nn.Linear(c * int(pool[0]) * int(pool[1]), out_dim)
        self.normalize = normalize
        self.out_dim = out_dim

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.convs(feat)).flatten(1)
        x = self.fc(x)
        return F.normalize(x, p=2, dim=1) if self.normalize else x
