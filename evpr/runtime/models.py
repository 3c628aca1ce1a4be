"""The exported network on ONNX Runtime or OpenVINO: :class:`ModelBundle` (no torch).

A ``MODEL_DIR`` (written by ``evpr export``, see ``docs/export.md``) holds three ONNX graphs and
``model.json``. :meth:`ModelBundle.load` checks the sha256 of every graph against ``model.json``
before it opens a session, and applies the preprocessing recorded there (via
:mod:`evpr.core.preprocess`), so the index builder and the service embed exactly as training did.

Runtime: the branches run on the backend and precision :func:`evpr.runtime.selection.resolve`
picks (``auto``: the fastest that passes the Recall@1 and parity gate, recorded in ``model.json``
by the export and re-measured on another CPU); the reranker always runs on ONNX Runtime in fp32
(it is tiny: matrix products, the export folds its FFTs into them; earlier exports
hold ONNX ``DFT`` nodes).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from evpr.confidence.served import Calibration
from evpr.core.errors import EvprError, ModelError
from evpr.core.hashing import check_files, sha256_file
from evpr.core.preprocess import frame_grid, preprocess_event_frames, preprocess_images
from evpr.events.edges import EdgeConfig, image_edges
from evpr.runtime.backends import (  # noqa: F401  (the graph files, re-exported)
    FP32_FILES,
    INT8_FILES,
    Runner,
    check_embedded_spec,
    open_runner,
)
from evpr.runtime.selection import MAX_RECALL_DROP as INT8_MAX_RECALL_DROP  # noqa: F401
from evpr.runtime.selection import Runtime, resolve

log = logging.getLogger(__name__)

MODEL_FORMAT = "evpr-models/1"
MODEL_JSON = "model.json"

_PROVIDER_ALIASES = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider"}


def read_model_json(model_dir: str | Path) -> dict[str, Any]:
    """Read and sanity-check ``MODEL_DIR/model.json``.

    Raises:
        ModelError: the directory or file is missing, not JSON, or not an evpr model directory.
    """
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ModelError(f"model directory {model_dir} does not exist (run 'evpr export' first)")
    path = model_dir / MODEL_JSON
    if not path.is_file():
        raise ModelError(f"{path} is missing: {model_dir} is not an exported model directory")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ModelError(f"{path}: field 'format' is {got!r}, expected {MODEL_FORMAT!r}")
    for key in ("files", "preprocess", "retrieval_dim", "cls_dim"):
        if key not in meta:
            raise ModelError(f"{path}: required field {key!r} is missing")
    spec = meta["preprocess"]
    if not isinstance(spec, dict) or not {"event", "image"} <= set(spec):
        raise ModelError(f"{path}: field 'preprocess' must hold 'event' and 'image' specs")
    return meta


def resolve_providers(providers: str | Sequence[str] | None) -> list[str]:
    """ONNX Runtime execution providers to use, CPU always last.

    ``None`` or ``"cpu"``: CPU only. ``"cuda"`` / ``"auto"`` / ``"CUDAExecutionProvider"``: CUDA
    when this onnxruntime build has it (else a warning and CPU). Full provider names pass through.
    """
    if providers is None:
        providers = ["cpu"]
    elif isinstance(providers, str):
        providers = [providers]
    available = set(ort.get_available_providers())
    out: list[str] = []
    for p in providers:
        name = "CUDAExecutionProvider" if p == "auto" else _PROVIDER_ALIASES.get(p.lower(), p)
        if name not in available:
            if p != "auto":
                log.warning("execution provider %s is not available here; using CPU", name)
            continue
        if name not in out:
            out.append(name)
    if "CPUExecutionProvider" in out:
        out.remove("CPUExecutionProvider")
    return [*out, "CPUExecutionProvider"]


class ModelBundle:
    """The three exported graphs of a ``MODEL_DIR`` with their preprocessing.

    Use :meth:`load`. ``batch_size`` bounds how many inputs one ``session.run`` gets.
    """

    def __init__(
        self,
        model_dir: Path,
        meta: dict[str, Any],
        sessions: dict[str, Runner],
        runtime: Runtime,
        batch_size: int = 16,
        selection: dict[str, Any] | None = None,
    ) -> None:
        self.model_dir = model_dir
        self.meta = meta
        self.sessions = (
            sessions  # role -> runner ("event", "image": the runtime's; "reranker": ORT)
        )
        self.runtime = runtime
        self.precision = runtime.precision
        self.backend = runtime.backend
        self.batch_size = batch_size
        self.selection = selection or {}
        self.providers = sessions["reranker"].providers

    @classmethod
    def load(
        cls,
        model_dir: str | Path,
        threads: int | None = None,
        providers: str | Sequence[str] | None = None,
        precision: str = "auto",
        backend: str = "auto",
        graphs: str | None = None,
    ) -> ModelBundle:
        """Open ``model_dir`` after checking its files.

        Args:
            model_dir: an exported model directory.
            threads: inference threads per graph (None: the backend's default, all cores).
            providers: ONNX Runtime providers, see :func:`resolve_providers` (None: CPU).
            precision: ``"auto"``, ``"fp32"``, ``"bf16"`` (OpenVINO, CPUs with bf16) or
                ``"int8"`` (ModelError if the export was not quantised).
            backend: ``"auto"``, ``"onnxruntime"`` or ``"openvino"`` (see
                :func:`evpr.runtime.selection.resolve` for how ``auto`` decides).
            graphs: keep ``auto`` to the ``"fp32"`` or ``"int8"`` graphs (an index's).

        Raises:
            ModelError: model.json missing/invalid, an ONNX file missing, corrupt, not matching
                its sha256, or whose embedded preprocessing differs from model.json; a runtime
                that is not available here.
        """
        model_dir = Path(model_dir)
        meta = read_model_json(model_dir)
        provider_list = resolve_providers(providers)
        if precision == "int8" and not meta.get("quantized"):
            raise ModelError(f"{model_dir} has no int8 graphs (export with --quantize)")
        on_gpu = provider_list[0] != "CPUExecutionProvider"
        runtime, how = resolve(meta, model_dir, backend, precision, threads, on_gpu, graphs)
        branch_files = INT8_FILES if runtime.precision == "int8" else FP32_FILES
        used = [branch_files["event"], branch_files["image"], FP32_FILES["reranker"]]
        for name in used:
            if name not in meta["files"]:
                raise ModelError(f"{model_dir / MODEL_JSON}: 'files' does not list {name}")
        problems = check_files(model_dir, {n: meta["files"][n] for n in used})
        if problems:
            detail = "; ".join(f"{model_dir / n}: {p}" for n, p in problems.items())
            raise ModelError(f"model directory {model_dir} is corrupt or incomplete: {detail}")
        sessions: dict[str, Runner] = {}
        for role in ("event", "image"):
            path = model_dir / branch_files[role]
            sessions[role] = open_runner(
                path, runtime.backend, runtime.precision, threads, provider_list
            )
            check_embedded_spec(sessions[role], path, meta["preprocess"])
        path = model_dir / FP32_FILES["reranker"]
        sessions["reranker"] = open_runner(path, "onnxruntime", "fp32", threads, provider_list)
        check_embedded_spec(sessions["reranker"], path, meta["preprocess"])
        log.info("loaded %s (%s, %s; %s)", model_dir, runtime.key, provider_list[0], how["how"])
        return cls(model_dir, meta, sessions, runtime, selection=how)

    # --- description ---------------------------------------------------------------------------
    @property
    def spec(self) -> dict[str, Any]:
        """The preprocessing spec (``{"event": {...}, "image": {...}}``, see evpr.core.preprocess)."""
        return self.meta["preprocess"]

    @property
    def retrieval_dim(self) -> int:
        return int(self.meta["retrieval_dim"])

    @property
    def cls_dim(self) -> int:
        return int(self.meta["cls_dim"])

    @property
    def rerank_depth(self) -> int | None:
        """The re-ranking depth chosen on val in training (model.json), or None."""
        v = self.meta.get("rerank_depth")
        return int(v) if isinstance(v, int) and v > 0 else None

    @property
    def rerank_recommended(self) -> bool | None:
        """Whether re-ranking beat the retrieval order on val in training (model.json
        ``rerank``), or None when the checkpoint did not record it."""
        v = self.meta.get("rerank")
        return v if isinstance(v, bool) else None

    @property
    def rerank_distance_weight(self) -> float:
        """The fused-score weight chosen on val with the depth (model.json
        ``rerank_distance_weight``; :mod:`evpr.core.scoring`); 0 (the paper's classifier order)
        when absent."""
        v = self.meta.get("rerank_distance_weight")
        return float(v) if isinstance(v, (int, float)) and v >= 0 else 0.0

    @property
    def rerank_edge_weight(self) -> float:
        """The edge check's weight chosen on val with the depth and the fused weight
        (model.json ``rerank_edge_weight``, descriptor-distance units per pixel of edge cost;
        :mod:`evpr.events.edges`); 0 (no edge check) when absent."""
        v = self.meta.get("rerank_edge_weight")
        return float(v) if isinstance(v, (int, float)) and v >= 0 else 0.0

    @cached_property
    def edge_config(self) -> EdgeConfig:
        """The edge check's parameters (model.json ``edge_check``; the defaults when absent),
        parsed once: every re-ranked request reads them."""
        d = self.meta.get("edge_check")
        if not isinstance(d, dict):
            return EdgeConfig()
        try:
            return EdgeConfig.from_dict(d)
        except (EvprError, TypeError) as exc:
            raise ModelError(f"{self.model_dir / MODEL_JSON}: bad 'edge_check': {exc}") from None

    @cached_property
    def calibration(self) -> Calibration:
        """The calibrators of ``p_correct`` (model.json ``calibration``, fitted on val by the
        re-ranker stage; :mod:`evpr.confidence`), parsed once; without the block, a
        :class:`~evpr.confidence.served.Calibration` that says why."""
        try:
            return Calibration.from_block(self.meta.get("calibration"))
        except EvprError as exc:
            raise ModelError(f"{self.model_dir / MODEL_JSON}: {exc}") from None

    @property
    def frame_grid(self) -> tuple[int, int]:
        """``(width, height)`` of the grid the query event frames are built on."""
        return frame_grid(self.spec["event"])

    def image_edges(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """bool (B, h, w) edge maps of BGR database images for the edge check
        (:func:`evpr.events.edges.image_edges` on this model's frame grid)."""
        cfg, grid = self.edge_config, self.frame_grid
        w, h = cfg.grid(*grid)
        if not len(images):
            return np.zeros((0, h, w), bool)
        return np.stack([image_edges(im, grid, cfg) for im in images])

    @property
    def identity(self) -> dict[str, Any]:
        """What identifies these models: preset, sha256 of every graph and of model.json, the
        runtime in use (precision, backend), the checkpoint sha256, and the descriptor sizes."""
        return {
            "preset": self.meta.get("preset"),
            "files": dict(self.meta["files"]),
            "model_json_sha256": sha256_file(self.model_dir / MODEL_JSON),
            "precision": self.precision,
            "backend": self.backend,
            "checkpoint_sha256": (self.meta.get("checkpoint") or {}).get("sha256"),
            "retrieval_dim": self.retrieval_dim,
            "cls_dim": self.cls_dim,
        }

    # --- inference -----------------------------------------------------------------------------
    def _run_branch(self, role: str, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sess = self.sessions[role]
        name = sess.input_names[0]
        retr, cls = [], []
        for i in range(0, len(x), self.batch_size):
            r, c = sess.run(["retrieval", "classification"], {name: x[i : i + self.batch_size]})
            retr.append(r)
            cls.append(c)
        return (
            np.concatenate(retr).astype(np.float32, copy=False),
            np.concatenate(cls).astype(np.float32, copy=False),
        )

    def embed_event_inputs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Preprocessed event frames float32 (B,1,H,W) -> (retr (B,Dr), cls (B,F))."""
        return self._run_branch("event", np.ascontiguousarray(x, dtype=np.float32))

    def embed_image_inputs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Preprocessed images float32 (B,3,H,W) -> (retr (B,Dr), cls (B,F))."""
        return self._run_branch("image", np.ascontiguousarray(x, dtype=np.float32))

    def embed_event_frames(
        self, frames: np.ndarray | Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Event frames uint8 (B,h,w) or (h,w) (any size; resized per spec) ->
        (retr float32 (B,Dr), cls float32 (B,F))."""
        return self.embed_event_inputs(preprocess_event_frames(frames, self.spec["event"]))

    def embed_images(
        self, images: np.ndarray | Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """BGR uint8 images (list of (h,w,3), or (B,h,w,3)) -> (retr (B,Dr), cls (B,F))."""
        return self.embed_image_inputs(preprocess_images(images, self.spec["image"]))

    def rerank(self, q_cls: np.ndarray, c_cls: np.ndarray) -> np.ndarray:
        """Similarity logits of a query against its candidates (higher = more similar).

        Args:
            q_cls: query classification feature (F,), or (B,F) with ``c_cls`` (B,K,F).
            c_cls: candidate classification features (K,F), or (B,K,F).

        Returns:
            float32 scores (K,), or (B,K) for batched input.
        """
        q = np.asarray(q_cls, dtype=np.float32)
        c = np.asarray(c_cls, dtype=np.float32)
        single = q.ndim == 1
        if single:
            q, c = q[None], c[None]
        if q.ndim != 2 or c.ndim != 3 or c.shape[0] != q.shape[0] or c.shape[2] != q.shape[1]:
            raise ModelError(
                f"rerank needs q (F,) and c (K,F) (or (B,F), (B,K,F)); got {q_cls.shape}, {c_cls.shape}"
            )
        if q.shape[1] != self.cls_dim:
            raise ModelError(f"rerank: feature size {q.shape[1]} != model cls_dim {self.cls_dim}")
        if c.shape[1] == 0:
            return np.zeros((q.shape[0], 0) if not single else (0,), np.float32)
        (scores,) = self.sessions["reranker"].run(
            ["scores"], {"query": np.ascontiguousarray(q), "candidates": np.ascontiguousarray(c)}
        )
        scores = scores.astype(np.float32, copy=False)
        return scores[0] if single else scores
