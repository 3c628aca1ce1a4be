"""NetVLAD-style hard-negative mining (Arandjelovic et al., Sec. 4).

A cache holds the retrieval descriptors of every pool image (database-modality train images),
computed in eval mode and refreshed every ``refresh_every`` steps during training. For each
anchor of a batch, ``n_candidates`` random far-away (> 35 m) pool images are drawn (0: all of
them, the whole train stretch) and the ``n_neg`` nearest to the anchor's current descriptor are
its hard negatives.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from evpr.learning.training.data import InputStore, TripletSet

log = logging.getLogger(__name__)


@torch.no_grad()
def embed(
    branch: torch.nn.Module,
    store: InputStore,
    samples: list,
    modality: str,
    device: torch.device,
    batch_size: int = 64,
    amp: bool = False,
    desc: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Eval-mode embeddings of ``samples``: (retr float32 (N, Dr), cls float32 (N, F))."""
    was = branch.training
    branch.eval()
    retr, cls = [], []
    it = range(0, len(samples), batch_size)
    for i in tqdm(
        it, desc=desc, leave=False, disable=desc is None or len(samples) < 4 * batch_size
    ):
        x = torch.from_numpy(store.batch(samples[i : i + batch_size], modality)).to(device)
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
            r, c = branch(x)
        retr.append(r.float().cpu().numpy())
        cls.append(c.float().cpu().numpy())
    branch.train(was)
    return np.concatenate(retr), np.concatenate(cls)


class DescriptorCache:
    """Retrieval descriptors of the triplet pools, for mining."""

    def __init__(self, triplets: TripletSet, modality: str):
        self.triplets = triplets
        self.modality = modality
        self.desc: dict[str, np.ndarray] = {}
        self.refreshed_at: int | None = None

    def refresh(self, branch, store: InputStore, device, step: int, amp: bool = False) -> None:
        for name, pool in self.triplets.pools.items():
            self.desc[name] = embed(branch, store, pool, self.modality, device, amp=amp)[0]
        self.refreshed_at = step
        log.debug("descriptor cache refreshed at step %d", step)

    def mine(
        self,
        anchor_ids: np.ndarray,
        anchor_desc: np.ndarray,
        n_neg: int,
        n_candidates: int,
        rng: np.random.Generator,
    ) -> list[np.ndarray]:
        """Hard negatives: for each anchor, pool indices (n_neg,) nearest among candidates
        (``n_candidates`` random far-away pool images; 0: all of them)."""
        out = []
        for a, q in zip(anchor_ids.tolist(), anchor_desc, strict=True):
            pname = self.triplets.anchor_pool[a]
            far = np.flatnonzero(self.triplets.far[a])
            if n_candidates and len(far) > n_candidates:
                far = rng.choice(far, n_candidates, replace=False)
            d = ((self.desc[pname][far] - q[None]) ** 2).sum(1)
            k = min(n_neg, len(far))
            out.append(far[np.argsort(d, kind="stable")[:k]])
        return out

    def state(self) -> dict[str, Any]:
        return {"refreshed_at": self.refreshed_at}
