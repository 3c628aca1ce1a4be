"""Checkpoints: ``torch.save`` of one dict in the documented format (docs/architecture.md).

``{"format": "evpr-checkpoint/1", "config": cfg.to_dict(), "preprocess": spec,
"state_dict": ..., "epoch": int, "metrics": dict, "modality": {"query", "database"}}``
plus optional training state (``optimizer``, ``step``...) used by ``--resume``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from evpr.core.atomic import atomic_path
from evpr.core.errors import ModelError
from evpr.core.preprocess import default_spec
from evpr.learning.model.config import ModelConfig
from evpr.learning.model.network import CrossModalNet

FORMAT = "evpr-checkpoint/1"


def checkpoint_dict(
    model: CrossModalNet,
    epoch: int = 0,
    metrics: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
    preprocess: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint dict of ``model`` (tensors moved to CPU).

    ``preprocess`` is the spec training used (``evpr.core.preprocess.default_spec(...)`` with the
    event-frame grid and frame parameters); None means ``default_spec(input_width, input_height)``.
    """
    cfg = model.config
    d: dict[str, Any] = {
        "format": FORMAT,
        "config": cfg.to_dict(),
        "preprocess": preprocess or default_spec(cfg.input_width, cfg.input_height),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "epoch": int(epoch),
        "metrics": dict(metrics or {}),
        "modality": {"query": cfg.query_modality, "database": cfg.database_modality},
    }
    if extra:
        d.update(extra)
    return d


def save_checkpoint(
    path: str | Path,
    model: CrossModalNet,
    epoch: int = 0,
    metrics: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
    preprocess: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` atomically to ``path`` (:func:`evpr.core.atomic.atomic_path`)."""
    path = Path(path)
    with atomic_path(path, parents=True) as tmp:
        torch.save(checkpoint_dict(model, epoch, metrics, extra, preprocess), tmp)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, validated (CPU tensors)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - truncated / not a torch file
        raise ModelError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        fmt = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ModelError(f"{path}: not an evpr checkpoint (format {fmt!r}, expected {FORMAT!r})")
    for key in ("config", "preprocess", "state_dict"):
        if key not in ckpt:
            raise ModelError(f"{path}: checkpoint has no {key!r}")
    return ckpt


def load_checkpoint(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[CrossModalNet, dict[str, Any]]:
    """Rebuild the network of a checkpoint, in eval mode on ``device``.

    Returns:
        (model, checkpoint dict without ``state_dict`` and optimizer state).
    """
    from evpr.learning.model.device import select_device

    ckpt = read_checkpoint(path)
    try:
        cfg = ModelConfig.from_dict(ckpt["config"])
    except TypeError as exc:
        raise ModelError(f"{path}: bad model config: {exc}") from exc
    model = CrossModalNet(cfg)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise ModelError(f"{path}: weights do not match its config: {exc}") from exc
    dev = device if isinstance(device, torch.device) else select_device(device)
    model.to(dev).eval()
    meta = {k: v for k, v in ckpt.items() if k not in ("state_dict", "optimizer", "scaler")}
    return model, meta
