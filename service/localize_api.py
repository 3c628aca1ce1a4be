"""``POST /localize`` (router): one chunk of events in, ranked places out.

The route reads the body under ``EVPR_MAX_BODY_BYTES`` and ``EVPR_BODY_TIMEOUT_S`` before it
takes an admission slot (at most ``EVPR_MAX_QUEUE`` admitted, else 503 with Retry-After), then
decodes and localises in a worker thread (``EVPR_WORKERS`` at a time) under
``EVPR_REQUEST_TIMEOUT_S``; a session's query also takes a sequence-matching step. The library's
errors become 4xx answers (``docs/service.md``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Annotated

import anyio
from fastapi import APIRouter, Depends, Request
from starlette.exceptions import HTTPException

from evpr.core.errors import EmptyWindowError, EvprError
from evpr.sequence import SequenceParams
from service.decode import CONTENT_TYPES, DecodeError, decode_body
from service.deps import AuthDep, MetricsDep, ResourcesDep, SequenceParamsDep, SettingsDep
from service.metrics import Metrics
from service.options import (
    query_options,
    rerank_distance_weight,
    rerank_edge_weight,
    resolve_options,
)
from service.pipeline import WindowTooDenseError, localize_with_shortlist
from service.resources import Resources
from service.schemas import ERROR_RESPONSES, LocalizeJsonIn, LocalizeOut
from service.sessions import SessionStore
from service.sessions_api import SessionsDep
from service.settings import Settings
from service.tracking import SessionOrderError, observation, resolve_method, sequence_step


def _inline_defs(schema: dict) -> dict:
    """``schema`` with its ``#/$defs/...`` references replaced by the definitions: pydantic's
    local ``$defs`` do not resolve once the schema is embedded in the OpenAPI document (whose
    root has no ``$defs``), so clients generated from it lost the body's types."""
    defs = schema.pop("$defs", {})

    def walk(node):
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return walk(dict(defs[ref.rsplit("/", 1)[1]]))
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


#: What each binary body holds (docs/service.md); options and geometry go in the query string.
_BINARY_BODIES = {
    "application/x-npy": "a NumPy .npy file of a structured array with fields x, y, t (us), p "
    "(allow_pickle is off); geometry: query width and height",
    "application/octet-stream": "packed little-endian 13-byte records: uint16 x, uint16 y, "
    "int64 t (us), uint8 p (>0: ON), sorted by t; geometry: query width and height",
    "application/x-evt3": "a Prophesee EVT 3.0 chunk (16-bit little-endian words), '%' header "
    "optional; geometry: query, else header, else the sensor the header names, else bounds",
    "application/x-evt2": "a Prophesee EVT 2.0 chunk (32-bit little-endian words); geometry as "
    "for EVT 3.0",
    "application/x-evt21": "a Prophesee EVT 2.1 chunk (64-bit little-endian words, 32-pixel "
    "masks); geometry as for EVT 3.0",
}
_BODY_DOC = {
    "application/json": {"schema": _inline_defs(LocalizeJsonIn.model_json_schema())},
    **{
        ct: {"schema": {"type": "string", "format": "binary", "description": _BINARY_BODIES[ct]}}
        for ct in CONTENT_TYPES[1:]
    },
}


class Admission:
    """Counts admitted ``/localize`` requests (event-loop only, so no lock is needed)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.count = 0

    def try_enter(self) -> bool:
        """Take a slot; False when ``limit`` requests already hold one."""
        if self.count >= self.limit:
            return False
        self.count += 1
        return True

    def leave(self) -> None:
        """Give the slot back."""
        self.count -= 1


async def get_admission(request: Request) -> Admission:
    """The app's admission counter (``app.state.admission``)."""
    return request.app.state.admission


async def get_limiter(request: Request) -> anyio.CapacityLimiter:
    """The worker threads' limiter, set by the lifespan; made here when the app runs without
    its lifespan (``httpx.ASGITransport``)."""
    state = request.app.state
    if state.limiter is None:
        state.limiter = anyio.CapacityLimiter(state.settings.workers)
    return state.limiter


AdmissionDep = Annotated[Admission, Depends(get_admission)]
LimiterDep = Annotated[anyio.CapacityLimiter, Depends(get_limiter)]

router = APIRouter()


async def _read_body(request: Request, limit: int) -> bytes:
    """The body, refusing (413) as soon as it exceeds ``limit`` bytes (declared or streamed)."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"body of {declared} bytes exceeds the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


@dataclass(frozen=True)
class _Query:
    """One admitted request, as its worker thread needs it."""

    res: Resources
    s: Settings
    sessions: SessionStore
    params: SequenceParams
    content_type: str | None
    body: bytes
    width: int | None
    height: int | None
    q_opts: dict
    t_read: float  # when the body had been read


def _work(q: _Query) -> dict:
    """Decode, localise and (for a session) take the sequence step: the worker thread's part."""
    res, s = q.res, q.s
    t_dec = time.perf_counter()
    stream, body_opts = decode_body(q.content_type, q.body, q.width, q.height, s.max_events)
    decode_ms = (time.perf_counter() - t_dec) * 1e3
    body_set = {k: v for k, v in body_opts.items() if v is not None}  # null: unset
    opts, top_k, depth = resolve_options({**q.q_opts, **body_set}, s, res)
    method = None
    if opts.session is not None:
        method = resolve_method(opts.sequence_method or s.sequence_method, res)
    weight = rerank_distance_weight(s, res)
    fused = bool(method and s.sequence_rerank and opts.rerank and weight > 0)
    out, short_cost, short_ids = localize_with_shortlist(
        res,
        stream,
        opts,
        top_k=top_k,
        rerank_depth=depth,
        distance_weight=weight,
        shortlist=s.sequence_depth if method else 0,
        max_events_per_s=s.max_events_per_s,
        rerank_shortlist=fused,
        edge_weight=rerank_edge_weight(s, res),
    )
    if method is not None:
        t_seq = time.perf_counter()
        obs = observation(res, out["window"]["t_end_us"], short_cost, short_ids)
        out["sequence"] = sequence_step(
            res,
            q.sessions,
            opts.session,
            obs,
            length=opts.sequence or s.sequence_length,
            method=method,
            params=q.params,
            top_k=top_k,
            costs="fused" if fused else "distance",
            fix_threshold=opts.fix_threshold,
        )
        out["sequence"]["costs"] = "fused" if fused else "distance"
        out["timings_ms"]["sequence"] = (time.perf_counter() - t_seq) * 1e3
    out["timings_ms"] = {
        "queue": (t_dec - q.t_read) * 1e3,
        "decode": decode_ms,
        **out["timings_ms"],
    }
    return out


async def _computed(q: _Query, limiter: anyio.CapacityLimiter, m: Metrics) -> dict:
    """:func:`_work` in a worker thread under EVPR_REQUEST_TIMEOUT_S, its errors as 4xx/503."""
    s = q.s
    try:
        with anyio.fail_after(s.request_timeout_s):
            # abandoned on timeout: the computation ends in its thread, unanswered
            return await anyio.to_thread.run_sync(_work, q, limiter=limiter, abandon_on_cancel=True)
    except TimeoutError:
        m.timeouts.inc()
        raise HTTPException(
            503,
            f"the request took longer than {s.request_timeout_s:g} s "
            "(EVPR_REQUEST_TIMEOUT_S); retry later",
            {"Retry-After": "1"},
        ) from None
    except DecodeError as exc:
        raise HTTPException(exc.status, exc.detail) from None
    except EmptyWindowError as exc:
        raise HTTPException(422, f"no usable events in the window: {exc}") from None
    except WindowTooDenseError as exc:
        raise HTTPException(413, str(exc)) from None
    except SessionOrderError as exc:
        raise HTTPException(409, str(exc)) from None
    except EvprError as exc:
        raise HTTPException(422, str(exc)) from None


@router.post(
    "/localize",
    response_model=LocalizeOut,
    responses=ERROR_RESPONSES,
    dependencies=[AuthDep],
    openapi_extra={"requestBody": {"required": True, "content": _BODY_DOC}},
)
async def localize_route(
    request: Request,
    res: ResourcesDep,
    s: SettingsDep,
    m: MetricsDep,
    admission: AdmissionDep,
    limiter: LimiterDep,
    sessions: SessionsDep,
    params: SequenceParamsDep,
):
    """One chunk of events in (JSON, .npy, packed records, EVT3/EVT2), ranked places out."""
    t0 = time.perf_counter()
    q_opts, width, height = query_options(request)
    try:  # a slow upload holds no admission slot, and cannot hold the connection forever
        with anyio.fail_after(s.body_timeout_s):
            body = await _read_body(request, s.max_body_bytes)
    except TimeoutError:
        raise HTTPException(408, f"the body did not arrive within {s.body_timeout_s:g} s") from None
    content_type = request.headers.get("content-type")
    if not admission.try_enter():
        m.rejected.inc()
        raise HTTPException(
            503,
            f"saturated: {s.max_queue} requests already admitted; retry later",
            {"Retry-After": "1"},
        )
    m.in_flight.inc()
    try:
        t_read = time.perf_counter()
        q = _Query(res, s, sessions, params, content_type, body, width, height, q_opts, t_read)
        out = await _computed(q, limiter, m)
        out["timings_ms"]["total"] = (time.perf_counter() - t0) * 1e3
        m.observe(out["timings_ms"], out["window"]["events"])
        return out
    finally:
        admission.leave()
        m.in_flight.dec()
