"""Request and response models of the HTTP API (pydantic)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

#: Most window lengths in one temporal-window ensemble.
MAX_WINDOWS = 8


class SensorIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    width: int = Field(..., gt=0, le=16384)
    height: int = Field(..., gt=0, le=16384)


class EventColumnsIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    x: list[int]
    y: list[int]
    t: list[int] = Field(..., description="timestamps in microseconds")
    p: list[int] = Field(..., description="polarity: >0 is ON")


class LocalizeOptions(BaseModel):
    """Options of ``POST /localize`` (JSON fields, or query parameters for binary bodies)."""

    model_config = ConfigDict(extra="forbid")

    top_k: int | None = Field(None, ge=1, description="matches returned")
    rerank: bool | None = Field(
        None,
        description="re-rank retrieval candidates with the CBP classifier; default: "
        "EVPR_DEFAULT_RERANK, else model.json's recommendation (it beat retrieval on val), else true",
    )
    rerank_depth: int | None = Field(None, ge=1, description="retrieval candidates re-ranked")
    t_end_us: int | None = Field(None, description="window end; default the chunk's last event")
    window_ms: float | None = Field(
        None, ge=0.001, le=10_000, description="window length in ms; default the model's (25)"
    )
    return_frame: bool = Field(False, description="include the event frame as a base64 PNG")
    windows_ms: list[Annotated[float, Field(ge=0.001, le=10_000)]] | None = Field(
        None,
        min_length=1,
        max_length=MAX_WINDOWS,
        description="temporal-window ensemble: several window lengths in ms ending at the same "
        "time (e.g. [10, 25, 50]; query string: 10,25,50), their descriptor distances fused; "
        "overrides window_ms",
    )
    session: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9._-]{1,64}$",
        description="sequence matching: the robot's session id (1-64 of A-Z a-z 0-9 . _ -); an "
        "unknown or expired one starts afresh. The answer gains a `sequence` block",
    )
    sequence: int | None = Field(
        None,
        ge=1,
        description="queries of the session the sequence estimate rests on at most (this one "
        "included); default EVPR_SEQUENCE_LENGTH, at most EVPR_SESSION_HISTORY",
    )
    sequence_method: Literal["auto", "hmm", "seqslam"] | None = Field(
        None,
        description="hmm (GPS only, any index), seqslam (the index's route order), auto: "
        "seqslam where the index has a route order, else hmm",
    )
    fix_threshold: float | None = Field(
        None,
        ge=0,
        le=1,
        description="the answer is a fix when its p_correct is at least this; default "
        "EVPR_FIX_THRESHOLD, else model.json's (chosen on val for precision 0.99)",
    )


class LocalizeJsonIn(LocalizeOptions):
    sensor: SensorIn
    events: EventColumnsIn


class Match(BaseModel):
    rank: int
    id: str
    lat: float
    lon: float
    timestamp: int | float | str | None = Field(
        None, description="the image's timestamp as the index stores it (datasets: t in us)"
    )
    path: str | None = None
    retrieval_distance: float
    rerank_score: float | None = Field(None, description="classifier probability in [0, 1]")
    edge_cost: float | None = Field(
        None,
        description="the edge check: mean distance (px) from the image's edges to the query's "
        "events (lower is better); null when the re-ranking did not use it",
    )


class Location(BaseModel):
    lat: float
    lon: float
    confidence: float = Field(
        ...,
        ge=0,
        le=1,
        description="the re-rank or descriptor evidence of the estimate "
        "(not a probability of being right: see p_correct)",
    )
    support: int = Field(..., description="matches that agree with the estimate (within 35 m)")
    p_correct: float | None = Field(
        None,
        ge=0,
        le=1,
        description="calibrated probability that the estimate lies within 35 m of the truth "
        "(null: models without a calibrator, or served at other weights than it was fitted at)",
    )


class FixFields(BaseModel):
    """Whether an answer is a fix (docs/confidence.md)."""

    fix: bool = Field(
        True,
        description="p_correct is at least fix_threshold; without p_correct every answer is "
        "a fix, as before calibration",
    )
    fix_threshold: float | None = Field(None, description="the threshold applied")
    fix_reason: str | None = Field(
        None, description="why the answer is no fix, or why it carries no p_correct"
    )


class Window(BaseModel):
    t_start_us: int
    t_end_us: int
    events: int = Field(..., description="events inside the window (after sensor mapping)")
    events_received: int
    lengths_ms: list[float] = Field(
        ..., description="window length(s) in ms: one, or a temporal-window ensemble's"
    )


class SequenceMatch(BaseModel):
    rank: int
    id: str
    lat: float
    lon: float
    probability: float = Field(..., ge=0, le=1, description="belief of the sequence in it")


class SequenceLocation(BaseModel):
    lat: float
    lon: float
    confidence: float = Field(..., ge=0, le=1, description="belief within 35 m of the estimate")
    p_correct: float | None = Field(
        None, ge=0, le=1, description="calibrated probability that it lies within 35 m"
    )


class SequenceOut(FixFields):
    session: str
    new: bool = Field(..., description="this request started the session (unknown or expired)")
    method: Literal["hmm", "seqslam"]
    costs: Literal["distance", "fused"] = Field(
        "distance",
        description="this query's costs: squared retrieval distances, or fused with the "
        "re-ranker's logits over the whole shortlist (EVPR_SEQUENCE_RERANK)",
    )
    length: int = Field(..., description="queries the estimate rests on (this one included)")
    queries: int = Field(..., description="queries the session has received")
    location: SequenceLocation
    matches: list[SequenceMatch] = Field(..., description="this query's candidates by belief")


class LocalizeOut(FixFields):
    matches: list[Match]
    location: Location
    window: Window
    timings_ms: dict[str, float]
    model: dict
    index: dict
    frame_png_base64: str | None = None
    sequence: SequenceOut | None = Field(None, description="present when a session was named")


class ErrorOut(BaseModel):
    detail: str


#: The error answers ``POST /localize`` and ``POST /admin/reload`` document in OpenAPI.
ERROR_RESPONSES = {s: {"model": ErrorOut} for s in (401, 408, 409, 413, 415, 422, 503)}
