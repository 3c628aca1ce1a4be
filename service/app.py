"""The FastAPI application: routes of the localisation service (see ``docs/service.md``)."""

from __future__ import annotations

import logging
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated

import anyio
from fastapi import Body, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, ConfigDict, ValidationError
from starlette.exceptions import HTTPException

from evpr import __version__
from evpr.errors import EmptyWindowError, EvprError
from evpr.sequence import SequenceParams
from service.decode import CONTENT_TYPES, DecodeError, decode_body
from service.deps import AuthDep, HolderDep, MetricsDep, ResourcesDep, SettingsDep
from service.images_api import router as images_router
from service.logs import RequestIdMiddleware
from service.metrics import Metrics, MetricsMiddleware
from service.multiproc import announce_reload, follow_reloads, stores
from service.pipeline import WindowTooDenseError, localize_with_shortlist
from service.recordings import DatasetSamples
from service.resources import ResourceHolder, Resources, load_resources
from service.schemas import ErrorOut, LocalizeJsonIn, LocalizeOptions, LocalizeOut
from service.sessions_api import SessionCollector
from service.sessions_api import router as sessions_router
from service.settings import Settings, runtime_options
from service.sources_api import router as sources_router
from service.tracking import SessionOrderError, observation, resolve_method, sequence_step
from service.viewer import router as viewer_router
from service.viewer import static_files
from service.watch import watch_index

log = logging.getLogger(__name__)

_OPTION_FIELDS = set(LocalizeOptions.model_fields)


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
_ERRORS = {s: {"model": ErrorOut} for s in (401, 408, 409, 413, 415, 422, 503)}


class ReloadIn(BaseModel):
    """``POST /admin/reload`` body; a missing field keeps the directory in use."""

    model_config = ConfigDict(extra="forbid")
    models_dir: Path | None = None
    index_dir: Path | None = None


def _error(status: int, detail: str, headers: dict[str, str] | None = None) -> HTTPException:
    return HTTPException(status_code=status, detail=detail, headers=headers)


def _first_error(exc: ValidationError | RequestValidationError) -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first.get("loc", ()) if p != "body") or "(body)"
    return f"invalid request field {loc!r}: {first.get('msg', 'invalid')}"


async def _read_body(request: Request, limit: int) -> bytes:
    """The body, refusing (413) as soon as it exceeds ``limit`` bytes (declared or streamed)."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise _error(413, f"body of {declared} bytes exceeds the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise _error(413, f"body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _query_options(request: Request) -> tuple[dict, int | None, int | None]:
    """Options and sensor geometry from the query string (422 on unknown or bad ones)."""
    q = request.query_params
    unknown = set(q) - _OPTION_FIELDS - {"width", "height"}
    if unknown:
        raise _error(
            422,
            f"unknown query parameter(s): {', '.join(sorted(unknown))} (known: "
            f"{', '.join(sorted(_OPTION_FIELDS | {'width', 'height'}))})",
        )
    opts: dict = {k: v for k, v in q.items() if k in _OPTION_FIELDS}
    if "windows_ms" in opts:  # a comma-separated list in the query string
        opts["windows_ms"] = [v.strip() for v in opts["windows_ms"].split(",")]
    try:
        LocalizeOptions.model_validate(opts)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise _error(422, f"invalid option {first['loc'][0]!r}: {first['msg']}") from None
    dims = []
    for key in ("width", "height"):
        v = q.get(key)
        if v is not None and not (v.isdigit() and 0 < int(v) <= 65535):
            raise _error(422, f"query parameter {key} must be an integer in 1..65535, got {v!r}")
        dims.append(int(v) if v is not None else None)
    return opts, dims[0], dims[1]


#: Re-ranking depth when neither the request, the settings nor model.json give one.
FALLBACK_RERANK_DEPTH = 20


def default_rerank_depth(s: Settings, res: Resources | None) -> int:
    """EVPR_DEFAULT_RERANK_DEPTH if set, else model.json's depth (chosen on val), else 20."""
    if s.default_rerank_depth is not None:
        return s.default_rerank_depth
    model_depth = res.models.rerank_depth if res is not None else None
    return model_depth or FALLBACK_RERANK_DEPTH


def rerank_distance_weight(s: Settings, res: Resources | None) -> float:
    """EVPR_RERANK_DISTANCE_WEIGHT if set, else model.json's (chosen on val), else 0."""
    if s.rerank_distance_weight is not None:
        return float(s.rerank_distance_weight)
    return res.models.rerank_distance_weight if res is not None else 0.0


def rerank_edge_weight(s: Settings, res: Resources | None) -> float:
    """EVPR_RERANK_EDGE_WEIGHT if set, else model.json's (chosen on val), else 0; 0 also when
    the index's edge maps do not fit the models (``Resources.edges``)."""
    if res is None or not res.edges:
        return 0.0
    if s.rerank_edge_weight is not None:
        return float(s.rerank_edge_weight)
    return res.models.rerank_edge_weight


def default_rerank(s: Settings, res: Resources | None) -> bool:
    """EVPR_DEFAULT_RERANK if set, else model.json's recommendation (re-ranking beat the
    retrieval order on val in training), else True (the paper's method)."""
    return default_rerank_source(s, res)[0]


def default_rerank_source(s: Settings, res: Resources | None) -> tuple[bool, str]:
    """:func:`default_rerank` and where it comes from: ``"EVPR_DEFAULT_RERANK"``,
    ``"model.json"`` or ``"fallback"`` (model.json does not say: older models)."""
    if s.default_rerank is not None:
        return s.default_rerank, "EVPR_DEFAULT_RERANK"
    rec = res.models.rerank_recommended if res is not None else None
    return (True, "fallback") if rec is None else (rec, "model.json")


def _options(
    raw: dict, s: Settings, res: Resources | None = None
) -> tuple[LocalizeOptions, int, int]:
    """Validated options (``rerank`` resolved) and the effective ``(top_k, rerank_depth)``."""
    try:
        opts = LocalizeOptions.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise _error(422, f"invalid option {first['loc'][0]!r}: {first['msg']}") from None
    for name in ("top_k", "rerank_depth"):
        v = getattr(opts, name)
        if v is not None and v > s.max_top_k:
            raise _error(422, f"invalid option {name!r}: {v} exceeds the limit of {s.max_top_k}")
    if opts.session is None and (opts.sequence is not None or opts.sequence_method):
        raise _error(422, "sequence and sequence_method need a session")
    if opts.sequence is not None and opts.sequence > s.session_history:
        raise _error(
            422,
            f"invalid option 'sequence': {opts.sequence} exceeds the session history of "
            f"{s.session_history} (EVPR_SESSION_HISTORY)",
        )
    if opts.rerank is None:
        opts = opts.model_copy(update={"rerank": default_rerank(s, res)})
    if opts.fix_threshold is None and s.fix_threshold is not None:
        opts = opts.model_copy(update={"fix_threshold": s.fix_threshold})
    return opts, opts.top_k or s.default_top_k, opts.rerank_depth or default_rerank_depth(s, res)


class Admission:
    """Counts admitted ``/localize`` requests (event-loop only, so no lock is needed)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.count = 0

    def try_enter(self) -> bool:
        if self.count >= self.limit:
            return False
        self.count += 1
        return True

    def leave(self) -> None:
        self.count -= 1


def create_app(settings: Settings | None = None, resources: Resources | None = None) -> FastAPI:
    """Build the app. ``resources`` already loaded (by ``evpr serve``) are used as they are;
    otherwise the directories in ``settings`` are loaded at start-up (lifespan), and a failure
    leaves the app alive but not ready (``/readyz`` 503 with the reason)."""
    settings = settings or Settings()
    holder = ResourceHolder()
    metrics = Metrics()
    admission = Admission(settings.max_queue)
    sequence_params = SequenceParams.from_dict(settings.sequence_params)  # EvprError if bad
    sessions, recordings = stores(settings)
    metrics.local.register(SessionCollector(sessions))
    if resources is not None:
        holder.set(resources)
        metrics.loaded(resources)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.limiter = anyio.CapacityLimiter(settings.workers)
        if holder.get() is None:
            if settings.models_dir and settings.index_dir:
                try:
                    res = await anyio.to_thread.run_sync(
                        lambda: load_resources(
                            settings.models_dir, settings.index_dir, **runtime_options(settings)
                        )
                    )
                    holder.set(res)
                    metrics.loaded(res)
                except Exception as exc:  # any failure: stay up, not ready, say why
                    log.error("could not load models/index: %s", exc)
                    holder.fail(str(exc))
            else:
                holder.fail("no models/index configured (EVPR_MODELS_DIR, EVPR_INDEX_DIR)")
        async with anyio.create_task_group() as tg:
            if settings.watch_index_s:
                tg.start_soon(
                    watch_index, holder, metrics, settings.watch_index_s, runtime_options(settings)
                )
            if settings.shared_dir:
                tg.start_soon(
                    follow_reloads, holder, metrics, settings.shared_dir, runtime_options(settings)
                )
            yield
            tg.cancel_scope.cancel()
        log.info("shutting down (%d requests in flight)", admission.count)

    app = FastAPI(title="evpr", version=__version__, lifespan=lifespan)
    app.state.settings = settings
    app.state.holder = holder
    app.state.metrics = metrics
    app.state.admission = admission
    app.state.sessions = sessions
    app.state.limiter = None
    app.state.recordings = recordings
    app.state.samples = DatasetSamples(settings.dataset_dir) if settings.dataset_dir else None
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_middleware(RequestIdMiddleware)  # outermost: the id covers every log line
    app.include_router(sessions_router)
    app.include_router(images_router)
    app.include_router(sources_router)
    app.include_router(viewer_router)
    app.mount("/ui/static", static_files, name="static")

    def limiter() -> anyio.CapacityLimiter:
        if app.state.limiter is None:  # the app runs without its lifespan (ASGITransport)
            app.state.limiter = anyio.CapacityLimiter(settings.workers)
        return app.state.limiter

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException):
        return JSONResponse(
            {"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers
        )

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": _first_error(exc)}, status_code=422)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception):
        log.exception("unexpected error on %s", request.url.path)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    @app.get("/healthz")
    async def healthz() -> dict:
        """Liveness: the process answers."""
        return {"status": "alive", "version": __version__}

    @app.get("/readyz")
    async def readyz(holder: HolderDep):
        """Readiness: 200 when models and index are loaded and agree, else 503 with the reason."""
        res = holder.get()
        if res is None:
            return JSONResponse({"ready": False, "reason": holder.reason}, status_code=503)
        return {"ready": True, "model": res.models_dir.name, "index": res.index_info()["id"]}

    @app.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}}},
    )
    async def metrics_route(m: MetricsDep):
        """Prometheus text exposition."""
        return Response(m.exposition(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/info")
    async def info(holder: HolderDep, s: SettingsDep) -> dict:
        """Version, models, index, frame parameters and limits."""
        res = holder.get()
        rerank, rerank_from = default_rerank_source(s, res)
        return {
            "version": __version__,
            "ready": res is not None,
            "reason": holder.reason or None,
            "model": {**res.model_info(), "runtime": res.runtime_info()} if res else None,
            "index": res.index_info() if res else None,
            "frame": {
                "grid": list(res.frame_grid),
                "window_us": res.frame_config.window_us,
                "config": res.frame_config.to_dict(),
            }
            if res
            else None,
            "limits": {
                "max_body_bytes": s.max_body_bytes,
                "max_events": s.max_events,
                "max_queue": s.max_queue,
                "workers": s.workers,
                "max_top_k": s.max_top_k,
                "max_sessions": s.max_sessions,
                "session_history": s.session_history,
                "session_ttl_s": s.session_ttl_s,
            },
            "defaults": {
                "top_k": s.default_top_k,
                "rerank": rerank,
                "rerank_from": rerank_from,
                "rerank_depth": default_rerank_depth(s, res),
                "rerank_distance_weight": rerank_distance_weight(s, res),
                "rerank_edge_weight": rerank_edge_weight(s, res),
                "edge_check": bool(res and res.edges),
                "sequence_length": s.sequence_length,
                "sequence_depth": s.sequence_depth,
                "sequence_rerank": s.sequence_rerank,
                "sequence_method": s.sequence_method,
                "sequence_resolved": resolve_method(s.sequence_method, res) if res else None,
                "sequence_params": sequence_params.to_dict(),
            },
            "auth": bool(s.api_key),
            "viewer": {
                "dataset": str(s.dataset_dir) if s.dataset_dir else None,
                "results": str(s.results_file) if s.results_file else None,
            },
        }

    @app.post(
        "/localize",
        response_model=LocalizeOut,
        responses=_ERRORS,
        dependencies=[AuthDep],
        openapi_extra={"requestBody": {"required": True, "content": _BODY_DOC}},
    )
    async def localize_route(request: Request, res: ResourcesDep, s: SettingsDep, m: MetricsDep):
        """One chunk of events in (JSON, .npy, packed records, EVT3/EVT2), ranked places out."""
        t0 = time.perf_counter()
        q_opts, width, height = _query_options(request)
        try:  # a slow upload holds no admission slot, and cannot hold the connection forever
            with anyio.fail_after(s.body_timeout_s):
                body = await _read_body(request, s.max_body_bytes)
        except TimeoutError:
            raise _error(408, f"the body did not arrive within {s.body_timeout_s:g} s") from None
        content_type = request.headers.get("content-type")
        if not admission.try_enter():
            m.rejected.inc()
            raise _error(
                503,
                f"saturated: {s.max_queue} requests already admitted; retry later",
                {"Retry-After": "1"},
            )
        m.in_flight.inc()
        try:
            t_read = time.perf_counter()

            def work() -> dict:
                t_dec = time.perf_counter()
                stream, body_opts = decode_body(content_type, body, width, height, s.max_events)
                decode_ms = (time.perf_counter() - t_dec) * 1e3
                body_set = {k: v for k, v in body_opts.items() if v is not None}  # null: unset
                opts, top_k, depth = _options({**q_opts, **body_set}, s, res)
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
                        sessions,
                        opts.session,
                        obs,
                        length=opts.sequence or s.sequence_length,
                        method=method,
                        params=sequence_params,
                        top_k=top_k,
                        costs="fused" if fused else "distance",
                        fix_threshold=opts.fix_threshold,
                    )
                    out["sequence"]["costs"] = "fused" if fused else "distance"
                    out["timings_ms"]["sequence"] = (time.perf_counter() - t_seq) * 1e3
                out["timings_ms"] = {
                    "queue": (t_dec - t_read) * 1e3,
                    "decode": decode_ms,
                    **out["timings_ms"],
                }
                return out

            try:
                with anyio.fail_after(s.request_timeout_s):
                    # abandoned on timeout: the computation ends in its thread, unanswered
                    out = await anyio.to_thread.run_sync(
                        work, limiter=limiter(), abandon_on_cancel=True
                    )
            except TimeoutError:
                m.timeouts.inc()
                raise _error(
                    503,
                    f"the request took longer than {s.request_timeout_s:g} s "
                    "(EVPR_REQUEST_TIMEOUT_S); retry later",
                    {"Retry-After": "1"},
                ) from None
            except DecodeError as exc:
                raise _error(exc.status, exc.detail) from None
            except EmptyWindowError as exc:
                raise _error(422, f"no usable events in the window: {exc}") from None
            except WindowTooDenseError as exc:
                raise _error(413, str(exc)) from None
            except SessionOrderError as exc:
                raise _error(409, str(exc)) from None
            except EvprError as exc:
                raise _error(422, str(exc)) from None
            out["timings_ms"]["total"] = (time.perf_counter() - t0) * 1e3
            m.observe(out["timings_ms"], out["window"]["events"])
            return out
        finally:
            admission.leave()
            m.in_flight.dec()

    @app.post(
        "/admin/reload",
        responses={**_ERRORS, 400: {"model": ErrorOut, "description": "the body is not JSON"}},
        dependencies=[AuthDep],
    )
    async def reload(
        holder: HolderDep,
        s: SettingsDep,
        m: MetricsDep,
        body: Annotated[ReloadIn | None, Body()] = None,
    ):
        """Load a new models/index pair completely, then swap it in; 409 keeps the old one."""
        body = body or ReloadIn()
        cur = holder.get()
        models_dir = body.models_dir or (cur.models_dir if cur else s.models_dir)
        index_dir = body.index_dir or (cur.index_dir if cur else s.index_dir)
        if not models_dir or not index_dir:
            raise _error(422, "reload needs models_dir and index_dir (none configured)")
        try:
            new = await anyio.to_thread.run_sync(
                lambda: holder.reload(models_dir, index_dir, **runtime_options(s))
            )
        except Exception as exc:  # EvprError, or anything a broken directory raises
            m.reloads.labels("refused").inc()
            log.warning("reload of %s, %s refused: %s", models_dir, index_dir, exc)
            kept = "the current models and index stay" if cur else "still not ready"
            raise _error(409, f"reload refused ({kept}): {exc}") from None
        m.reloads.labels("ok").inc()
        m.loaded(new)
        if s.shared_dir:  # the other processes follow (service.multiproc)
            announce_reload(s.shared_dir, models_dir, index_dir)
        return {"reloaded": True, "model": new.model_info(), "index": new.index_info()}

    return app
