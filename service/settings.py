"""Service settings, read from the environment with the ``EVPR_`` prefix (pydantic-settings).

Example: ``EVPR_INDEX_DIR=demo/index EVPR_MODELS_DIR=demo/models EVPR_API_KEY=s3cret evpr serve``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Everything the service can be told; every field is ``EVPR_<NAME>`` in the environment."""

    model_config = SettingsConfigDict(env_prefix="EVPR_", extra="ignore")

    index_dir: Path | None = Field(None, description="INDEX_DIR built by `evpr index build`")
    models_dir: Path | None = Field(None, description="MODEL_DIR written by `evpr export`")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free one)")

    ort_threads: int | None = Field(
        None, ge=1, description="inference threads per graph (ONNX Runtime or OpenVINO)"
    )
    backend: Literal["auto", "onnxruntime", "openvino"] = Field(
        "auto", description="inference backend of the branches (auto: measured and gated)"
    )
    precision: Literal["auto", "fp32", "bf16", "int8"] = Field(
        "auto", description="inference precision (auto: the fastest that passes the gate)"
    )
    faiss_threads: int | None = Field(None, ge=1, description="FAISS OpenMP threads")
    workers: int = Field(
        2, ge=1, description="requests computed at once per process (thread pool size)"
    )
    processes: int = Field(
        1, ge=1, le=64, description="serving processes (evpr serve --processes); see shared_dir"
    )
    shared_dir: Path | None = Field(
        None,
        description="state the processes share (sessions, uploads, metrics, reloads); set by "
        "evpr serve --processes N, a private temporary directory unless given",
    )
    mmap_index: bool = Field(
        False, description="memory-map the FAISS index (on with several processes)"
    )
    max_queue: int = Field(16, ge=1, description="requests admitted at once; more get 503")
    max_body_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="413 above this")
    max_events: int = Field(5_000_000, ge=1, description="413 for chunks with more events")
    max_events_per_s: float = Field(
        200e6,
        ge=0,
        description="413 for a window with more events per second (0: no limit); 200 M/s is "
        "above the peak rate of today's HD sensors",
    )
    body_timeout_s: float = Field(30.0, gt=0, description="408 if the body takes longer")
    request_timeout_s: float = Field(
        30.0, gt=0, description="503 if decoding and computing a request take longer"
    )
    api_key: str | None = Field(None, description="if set, /localize and /admin need a Bearer key")

    shutdown_timeout_s: float = Field(
        10.0, gt=0, description="on SIGTERM, wait this long for requests in flight"
    )
    log_level: str = Field("info", description="uvicorn log level")
    log_format: Literal["json", "text"] = Field(
        "json", description="json: one JSON object a line, with the request id; text: readable"
    )

    default_top_k: int = Field(10, ge=1, le=1000)
    default_rerank_depth: int | None = Field(
        None,
        ge=1,
        le=1000,
        description="candidates re-ranked when a request does not say; unset: the depth chosen "
        "on val in training (model.json rerank_depth), else 20",
    )
    default_rerank: bool | None = Field(
        None,
        description="re-rank when a request does not say; unset: as model.json recommends "
        "(re-ranking beat retrieval on val in training), else true",
    )
    rerank_distance_weight: float | None = Field(
        None,
        ge=0,
        description="re-ranked order by logit - w * squared descriptor distance; unset: "
        "model.json's rerank_distance_weight (chosen on val), else 0 (the classifier order)",
    )
    rerank_edge_weight: float | None = Field(
        None,
        ge=0,
        description="the edge check's weight in the fused score (logit - w * (distance + "
        "edge_weight * edge cost)); unset: model.json's rerank_edge_weight (chosen on val), "
        "else 0; 0 turns the check off",
    )
    fix_threshold: float | None = Field(
        None,
        ge=0,
        le=1,
        description="an answer (and a sequence estimate) is a fix when its p_correct is at "
        "least this; unset: model.json's thresholds (chosen on val for precision 0.99)",
    )
    max_top_k: int = Field(200, ge=1, description="top_k and rerank_depth above this are 422")

    max_sessions: int = Field(
        1000, ge=1, description="sessions kept at once; the least recently used is evicted"
    )
    session_history: int = Field(
        20, ge=1, le=1000, description="shortlists kept per session (the longest sequence)"
    )
    session_ttl_s: float = Field(600.0, gt=0, description="a session idle this long expires")
    sequence_length: int = Field(
        10, ge=1, description="queries a sequence estimate rests on when a request does not say"
    )
    sequence_depth: int = Field(
        30, ge=1, le=1000, description="candidates per query kept for sequence matching"
    )
    sequence_rerank: bool = Field(
        True,
        description="a session request that re-ranks (with a fused weight > 0) scores its whole "
        "sequence shortlist with the classifier and matches on the fused costs",
    )
    sequence_method: Literal["auto", "hmm", "seqslam"] = Field(
        "auto", description="when a request does not say (auto: seqslam with a route order)"
    )
    sequence_params: dict[str, float | int] = Field(
        default_factory=dict,
        description='evpr.sequence.SequenceParams fields as JSON, e.g. {"max_speed_mps": 15}',
    )

    dataset_dir: Path | None = Field(
        None, description="a dataset whose test samples the web viewer offers (with ground truth)"
    )
    results_file: Path | None = Field(
        None, description="an evaluation's results.json for the viewer's results page"
    )
    max_upload_bytes: int = Field(
        256 * 1024 * 1024, ge=1024, description="413 for a larger recording uploaded to the viewer"
    )
    max_recordings: int = Field(4, ge=1, description="uploaded recordings kept (LRU)")
    watch_index_s: float | None = Field(
        None,
        gt=0,
        description="check INDEX_DIR this often (s) and swap a new version in by itself "
        "(evpr index add/remove); unset: only POST /admin/reload",
    )


def runtime_options(settings: Settings) -> dict:
    """The keyword arguments of :func:`service.resources.load_resources` that settings fix."""
    return {
        "ort_threads": settings.ort_threads,
        "faiss_threads": settings.faiss_threads,
        "backend": settings.backend,
        "precision": settings.precision,
        "mmap_index": settings.mmap_index or settings.processes > 1,
    }
