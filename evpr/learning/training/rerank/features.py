"""The re-ranker stage's feature cache: frozen backbone feature maps, several views a sample.

With the backbones and the retrieval heads frozen, the re-ranker's trainable part (the
classification heads f_omega + FC of both branches and the MLP g_tau; Ji et al., Sec. III-E)
only ever sees its input: the backbone's output F_i = f_theta(I_i), or with ``cls_input =
"retrieval"`` the retrieval head's local features (NetVLAD's input). That is computed once per
input view and kept as float16 ``(N, V, C, h, w)``: view 0 is the evaluation view (the serving
preprocessing), views 1.. are random crops (the training augmentation of
:func:`evpr.learning.training.data.random_crop`). An epoch then runs only the small heads, seconds on a
CPU. Caches larger than ``max_memory_bytes`` are memory-mapped from a file instead of held in
memory (the ``paper`` preset's 512 x 21 x 16 maps are 344 KB a view in float16).

The retrieval descriptors of view 0 are computed in the same pass (the shortlists are mined
with them).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from evpr.datasets.format import Sample
from evpr.learning.training.data import InputStore

log = logging.getLogger(__name__)


class FeatureCache:
    """Backbone feature maps of ``samples``: float16 ``(N, V, C, h, w)`` (array or memmap).

    Attributes:
        samples: the cached samples, row order.
        feats: the maps; ``path`` is the backing file when memory-mapped, else None.
        desc: float32 (N, Dr) retrieval descriptors of view 0.
    """

    def __init__(
        self, samples: list[Sample], feats: np.ndarray, desc: np.ndarray, path: Path | None
    ):
        self.samples = samples
        self.feats = feats
        self.desc = desc
        self.path = path

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def views(self) -> int:
        return int(self.feats.shape[1])

    def get(self, rows: np.ndarray, views: np.ndarray | None = None) -> torch.Tensor:
        """float32 (B, C, h, w) maps of ``rows`` (view 0 when ``views`` is None)."""
        rows = np.asarray(rows, dtype=np.int64)
        v = np.zeros_like(rows) if views is None else np.asarray(views, dtype=np.int64)
        return torch.from_numpy(np.asarray(self.feats[rows, v], dtype=np.float32))

    def close(self) -> None:
        """Drop the maps (and delete the backing file of a memory-mapped cache)."""
        self.feats = np.zeros((0, *self.feats.shape[1:]), np.float16)
        if self.path is not None:
            self.path.unlink(missing_ok=True)
            self.path = None


@torch.no_grad()
def build_feature_cache(
    branch: torch.nn.Module,
    store: InputStore,
    samples: list[Sample],
    modality: str,
    device: torch.device,
    views: int = 1,
    rng: np.random.Generator | None = None,
    min_crop: float = 0.8,
    batch_size: int = 64,
    amp: bool = False,
    max_memory_bytes: int = 2 << 30,
    spill_dir: Path | None = None,
    desc: str = "features",
) -> FeatureCache:
    """Classification-head inputs of ``samples`` (``views`` views each) and their view-0
    descriptors (:meth:`evpr.learning.model.network.Branch.heads_from_backbone`).

    Args:
        branch: an :class:`evpr.learning.model.network.Branch` (kept in eval mode: frozen statistics).
        store: the inputs (already loaded for ``samples``).
        views: 1 (evaluation view only) or more (then ``views - 1`` random crops, drawn from
            ``rng``).
        max_memory_bytes: above this size the cache is a memory-mapped ``.npy`` in
            ``spill_dir`` (required then).
    """
    if views > 1 and rng is None:
        raise ValueError("views > 1 needs an rng for the random crops")
    was = branch.training
    branch.eval()
    n = len(samples)
    feats: np.ndarray | None = None
    path: Path | None = None
    descs = []
    for v in range(views):
        bar = tqdm(
            range(0, n, batch_size), desc=f"{desc} view {v + 1}/{views}", leave=False, unit="batch"
        )
        for i in bar:
            chunk = samples[i : i + batch_size]
            x = store.batch(chunk, modality, rng if v else None, min_crop)
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
                f = branch.backbone(torch.from_numpy(x).to(device))
                desc_v, f = branch.heads_from_backbone(f, descriptor=v == 0)
                if desc_v is not None:
                    descs.append(desc_v.float().cpu().numpy())
            f = f.float().cpu().numpy().astype(np.float16)
            if feats is None:
                shape = (n, views, *f.shape[1:])
                size = int(np.prod(shape)) * 2
                if size > max_memory_bytes:
                    if spill_dir is None:
                        raise ValueError(f"a {size / 2**30:.1f} GiB feature cache needs spill_dir")
                    spill_dir.mkdir(parents=True, exist_ok=True)
                    path = spill_dir / f"{desc.replace(' ', '_')}.f16.npy"
                    feats = np.lib.format.open_memmap(path, "w+", np.float16, shape)
                    log.info("%s: %.2f GiB, memory-mapped at %s", desc, size / 2**30, path)
                else:
                    feats = np.empty(shape, np.float16)
            feats[i : i + len(chunk), v] = f
    branch.train(was)
    if feats is None:
        feats = np.zeros((0, views, 1, 1, 1), np.float16)
    d = np.concatenate(descs) if descs else np.zeros((0, 0), np.float32)
    return FeatureCache(list(samples), feats, np.ascontiguousarray(d, np.float32), path)
