"""The loaded models and index, shared by all requests, and their atomic swap on reload.

A request takes a reference to the current :class:`Resources` once and uses it to the end, so a
reload (``POST /admin/reload``) never changes what a request in flight sees: it finishes on
the old models and index, which are freed when the last such request drops them.
"""

from __future__ import annotations

import copy
import logging
import threading
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import Any

from evpr.core.errors import EvprError
from evpr.core.preprocess import frame_grid
from evpr.events.frame import FrameConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Resources:
    models: Any  # evpr.runtime.models.ModelBundle
    index: Any  # evpr.runtime.index_store.IndexStore
    models_dir: Path
    index_dir: Path
    frame_config: FrameConfig
    frame_grid: tuple[int, int]  # (width, height) the event frames are built on
    edges: bool = False  # the index's edge maps fit these models: the edge check can run

    @cached_property
    def _model_info(self) -> dict:
        return {"dir": str(self.models_dir), **self.models.identity}  # hashes model.json: once

    def model_info(self) -> dict:
        """The models' identity (preset, sha256 of each graph, backend, precision, dims) and
        directory: what every ``/localize`` answer names."""
        return copy.deepcopy(self._model_info)

    def runtime_info(self) -> dict:
        """How the runtime was chosen (``how``) and every candidate with its event-branch
        latency and gate verdict (:mod:`evpr.runtime.selection`), for ``/info``."""
        sel = getattr(self.models, "selection", None) or {}
        keys = ("backend", "precision", "event_ms", "recall_drop", "admitted", "reason")
        return {
            "how": sel.get("how"),
            "candidates": [{k: r.get(k) for k in keys} for r in sel.get("candidates") or []],
        }

    def index_info(self) -> dict:
        """The index's directory, size, FAISS factory, creation time and id."""
        m = self.index.manifest
        return {
            "dir": str(self.index_dir),
            "count": len(self.index),
            "factory": m.get("factory"),
            "created": m.get("created"),
            "id": m.get("index_id") or m.get("checksums", {}).get("index.faiss"),
        }


def frame_setup(spec: dict) -> tuple[FrameConfig, tuple[int, int]]:
    """The event-frame parameters and grid recorded in the models' preprocessing spec."""
    ev = spec["event"]
    grid = frame_grid(ev)
    known = {f.name for f in fields(FrameConfig)}
    params = {k: v for k, v in (ev.get("frame") or {}).items() if k in known}
    return FrameConfig(**params), grid


def load_resources(
    models_dir: Path,
    index_dir: Path,
    ort_threads: int | None = None,
    faiss_threads: int | None = None,
    backend: str = "auto",
    precision: str = "auto",
    mmap_index: bool = False,
) -> Resources:
    """Load and cross-check a MODEL_DIR and an INDEX_DIR.

    ``mmap_index`` memory-maps the FAISS index read-only (several processes then share one
    copy in the page cache) instead of reading it into this process's memory.

    With ``precision="auto"`` the runtime is chosen among those reading the graphs the index
    was embedded with (fp32 or int8), so an index and its queries always share a graph family.

    Raises:
        EvprError: a directory is missing or broken, or the index was not built with these models.
    """
    from evpr.runtime.index_store import IndexStore
    from evpr.runtime.models import ModelBundle

    models_dir, index_dir = Path(models_dir), Path(index_dir)
    if faiss_threads:
        import faiss

        faiss.omp_set_num_threads(int(faiss_threads))
    index = IndexStore.load(index_dir, mmap_index=mmap_index)
    models = ModelBundle.load(
        models_dir,
        threads=ort_threads,
        backend=backend,
        precision=precision,
        graphs=index.graphs if precision == "auto" else None,
    )
    problem = index.check_models(models)
    if problem:
        raise EvprError(f"index {index_dir} does not match models {models_dir}: {problem}")
    frame_config, grid = frame_setup(models.spec)
    edges = edge_check_usable(models, index)
    if models.calibration.reason:  # parsed here: a malformed block refuses the load
        log.warning("p_correct off: %s", models.calibration.reason)
    log.info("loaded models %s and index %s (%d images)", models_dir, index_dir, len(index))
    return Resources(models, index, models_dir, index_dir, frame_config, grid, edges)


def edge_check_usable(models: Any, index: Any) -> bool:
    """Whether the index's edge maps were made as these models' edge check reads them (the
    same :class:`~evpr.runtime.index_store.EdgeLayout`: parameters and grids, as ``evpr index
    add`` requires); logs why not when model.json asks for the check."""
    from evpr.runtime.index_store import EdgeLayout

    wanted = models.rerank_edge_weight > 0
    theirs = EdgeLayout.of_bundle(models)
    if not index.has_edges:
        why = "the index has no edge maps (built before they existed: rebuild it)"
    elif index.edge_layout != theirs:
        why = (
            f"the index's edge maps ({index.edge_layout.to_manifest()}) differ from the "
            f"models' ({theirs.to_manifest()})"
        )
    else:
        return True
    if wanted:
        log.warning("edge check off: %s; re-ranking uses the logit and distance only", why)
    return False


class ResourceHolder:
    """Holds the current :class:`Resources` (or the reason there are none) and swaps atomically."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._reload_lock = threading.Lock()  # one reload at a time
        self._current: Resources | None = None
        self.reason: str = "models and index not loaded yet"

    def get(self) -> Resources | None:
        return self._current

    def set(self, res: Resources) -> None:
        with self._lock:
            self._current = res
            self.reason = ""

    def fail(self, reason: str) -> None:
        with self._lock:
            if self._current is None:
                self.reason = reason

    def reload(self, models_dir: Path, index_dir: Path, **kw) -> Resources:
        """Load the new pair completely, then swap; a broken pair raises and the old one stays.

        Requests that already hold the old :class:`Resources` finish on it; it is freed when
        the last of them drops its reference.
        """
        with self._reload_lock:
            new = load_resources(models_dir, index_dir, **kw)
            self.set(new)
        log.info("reloaded: models %s, index %s", new.models_dir, new.index_dir)
        return new
