"""The cross-modal network of Ji et al. (Sec. III), in PyTorch.

Submodules: ``config`` (ModelConfig, presets), ``backbone``, ``netvlad``, ``heads``, ``cbp``,
``network`` (Branch, CrossModalNet), ``checkpoint``, ``device``. The names below are exported
lazily (``from evpr.learning.model import load_checkpoint``): importing the package alone does not
import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ModelConfig": "evpr.learning.model.config",
    "PRESETS": "evpr.learning.model.config",
    "get_preset": "evpr.learning.model.config",
    "VGGBackbone": "evpr.learning.model.backbone",
    "load_vgg16_weights": "evpr.learning.model.backbone",
    "NetVLAD": "evpr.learning.model.netvlad",
    "RetrievalHead": "evpr.learning.model.heads",
    "ClassificationHead": "evpr.learning.model.heads",
    "CompactBilinearPooling": "evpr.learning.model.cbp",
    "Reranker": "evpr.learning.model.cbp",
    "DenseReranker": "evpr.learning.model.cbp",
    "Branch": "evpr.learning.model.network",
    "CrossModalNet": "evpr.learning.model.network",
    "save_checkpoint": "evpr.learning.model.checkpoint",
    "load_checkpoint": "evpr.learning.model.checkpoint",
    "read_checkpoint": "evpr.learning.model.checkpoint",
    "select_device": "evpr.learning.model.device",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'evpr.learning.model' has no attribute {name!r}")
