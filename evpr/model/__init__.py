"""The cross-modal network of Ji et al. (Sec. III), in PyTorch.

Submodules: ``config`` (ModelConfig, presets), ``backbone``, ``netvlad``, ``heads``, ``cbp``,
``network`` (Branch, CrossModalNet), ``checkpoint``, ``device``. The names below are exported
lazily (``from evpr.model import load_checkpoint``): importing the package alone does not
import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ModelConfig": "evpr.model.config",
    "PRESETS": "evpr.model.config",
    "get_preset": "evpr.model.config",
    "VGGBackbone": "evpr.model.backbone",
    "load_vgg16_weights": "evpr.model.backbone",
    "NetVLAD": "evpr.model.netvlad",
    "RetrievalHead": "evpr.model.heads",
    "ClassificationHead": "evpr.model.heads",
    "CompactBilinearPooling": "evpr.model.cbp",
    "Reranker": "evpr.model.cbp",
    "DenseReranker": "evpr.model.cbp",
    "Branch": "evpr.model.network",
    "CrossModalNet": "evpr.model.network",
    "save_checkpoint": "evpr.model.checkpoint",
    "load_checkpoint": "evpr.model.checkpoint",
    "read_checkpoint": "evpr.model.checkpoint",
    "select_device": "evpr.model.device",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'evpr.model' has no attribute {name!r}")
