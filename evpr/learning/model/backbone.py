"""The backbone f_theta (Ji et al., Sec. III-C): VGG16's conv layers up to conv5_3, or a
narrower VGG-style stack with the same layout.

The layer layout follows torchvision's ``vgg16().features`` (conv, [bn,] relu, ..., maxpool),
so a torchvision-format VGG16 state dict loads by index (``features.{i}.weight``). Weights are
only ever read from a local file; nothing is downloaded.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torch import nn

from evpr.core.errors import ModelError

log = logging.getLogger(__name__)


class VGGBackbone(nn.Module):
    """A VGG-style conv stack.

    Args:
        in_channels: 1 for event frames, 3 for RGB / APS images.
        cfg: layer list; an int is a 3x3 conv (padding 1) + ReLU, ``"M"`` a 2x2 max-pool.
        batch_norm: insert BatchNorm2d after every conv (torchvision ``vgg16_bn`` layout).

    ``forward(x (B, in_channels, H, W)) -> (B, out_channels, H / 2^p, W / 2^p)`` with p the
    number of pools (floor division at each pool).
    """

    def __init__(self, in_channels: int, cfg: list[int | str], batch_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for v in cfg:
            if v == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
                continue
            layers.append(nn.Conv2d(c, int(v), kernel_size=3, padding=1))
            if batch_norm:
                layers.append(nn.BatchNorm2d(int(v)))
            layers.append(nn.ReLU(inplace=True))
            c = int(v)
        self.features = nn.Sequential(*layers)
        self.in_channels = in_channels
        self.out_channels = c
        self.num_pools = sum(1 for v in cfg if v == "M")
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)

    def output_size(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) of the feature map for an input of ``height`` x ``width``."""
        for _ in range(self.num_pools):
            height, width = height // 2, width // 2
        return height, width


def load_vgg16_weights(backbone: VGGBackbone, path: str | Path) -> int:
    """Initialise ``backbone`` from a local torchvision-format VGG16 state dict.

    Keys ``features.{i}.weight`` / ``.bias`` are matched by index and shape. For a 1-channel
    (event) backbone the first conv's RGB filters are summed over the input channels.

    Returns:
        The number of tensors loaded.

    Raises:
        ModelError: the file is missing, unreadable, or no tensor matches.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"VGG16 weights file {path} does not exist")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise ModelError(f"cannot read VGG16 weights {path}: {exc}") from exc
    if isinstance(sd, dict) and "state_dict" in sd:
        sd = sd["state_dict"]
    own = backbone.state_dict()
    loaded = 0
    new = {}
    for key, t in own.items():
        src = sd.get(key)
        if src is None:
            continue
        if key == "features.0.weight" and src.shape[1] == 3 and t.shape[1] == 1:
            src = src.sum(dim=1, keepdim=True)
        if tuple(src.shape) != tuple(t.shape):
            log.warning(
                "VGG16 weights: %s has shape %s, expected %s; skipped", key, src.shape, t.shape
            )
            continue
        new[key] = src.to(t.dtype)
        loaded += 1
    if loaded == 0:
        raise ModelError(f"{path}: no tensor matches the backbone (is it a torchvision VGG16?)")
    backbone.load_state_dict(new, strict=False)
    log.info("loaded %d/%d backbone tensors from %s", loaded, len(own), path)
    return loaded
