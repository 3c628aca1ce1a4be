"""The FastAPI application of the localisation service (see ``docs/service.md``).

:func:`create_app` builds the shared state on ``app.state`` (settings, the resource holder,
metrics, admission, the session and upload stores, the sequence parameters), includes one
router per concern and registers the error handlers; the routes reach the state through the
dependencies of ``service.deps`` and their own modules:

| router | routes |
|---|---|
| ``service.operations_api`` | ``/healthz``, ``/readyz``, ``/metrics``, ``/info``, ``/admin/*`` |
| ``service.localize_api`` | ``POST /localize`` |
| ``service.sessions_api`` | ``/sessions`` |
| ``service.images_api``, ``service.sources_api``, ``service.viewer`` | the web viewer's |

The option defaults (``default_rerank_depth`` and the rest) live in ``service.options`` and
are importable from here as before.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException

from evpr import __version__
from evpr.sequence import SequenceParams
from service.images_api import router as images_router
from service.localize_api import Admission
from service.localize_api import router as localize_router
from service.logs import RequestIdMiddleware
from service.metrics import Metrics, MetricsMiddleware
from service.multiproc import follow_reloads, stores
from service.operations_api import ReloadIn, admin_router
from service.operations_api import router as operations_router
from service.options import (
    FALLBACK_RERANK_DEPTH,
    default_rerank,
    default_rerank_depth,
    default_rerank_source,
    rerank_distance_weight,
    rerank_edge_weight,
)
from service.recordings import DatasetSamples
from service.resources import ResourceHolder, Resources, load_resources
from service.sessions_api import SessionCollector
from service.sessions_api import router as sessions_router
from service.settings import Settings, runtime_options
from service.sources_api import router as sources_router
from service.viewer import router as viewer_router
from service.viewer import static_files
from service.watch import watch_index

__all__ = [
    "FALLBACK_RERANK_DEPTH",
    "Admission",
    "ReloadIn",
    "create_app",
    "default_rerank",
    "default_rerank_depth",
    "default_rerank_source",
    "rerank_distance_weight",
    "rerank_edge_weight",
]

log = logging.getLogger(__name__)


def _first_error(exc: ValidationError | RequestValidationError) -> str:
    """The first validation error, as one line naming the field."""
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first.get("loc", ()) if p != "body") or "(body)"
    return f"invalid request field {loc!r}: {first.get('msg', 'invalid')}"


async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
    """An HTTP error as ``{"detail": ...}`` with its status and headers."""
    return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """A request that fails validation: 422 naming the first bad field."""
    return JSONResponse({"detail": _first_error(exc)}, status_code=422)


async def internal_error(request: Request, exc: Exception) -> JSONResponse:
    """Anything else: logged with its traceback, a JSON 500 naming the exception's type."""
    log.exception("unexpected error on %s", request.url.path)
    return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)


async def _load_configured(settings: Settings, holder: ResourceHolder, metrics: Metrics) -> None:
    """Load the configured directories into ``holder``; a failure leaves it not ready (why)."""
    if not (settings.models_dir and settings.index_dir):
        holder.fail("no models/index configured (EVPR_MODELS_DIR, EVPR_INDEX_DIR)")
        return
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


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start-up: the worker limiter, the resources (unless given), the index watcher and the
    reload follower; shut-down: stop them."""
    settings, holder, metrics = app.state.settings, app.state.holder, app.state.metrics
    app.state.limiter = anyio.CapacityLimiter(settings.workers)
    if holder.get() is None:
        await _load_configured(settings, holder, metrics)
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
    log.info("shutting down (%d requests in flight)", app.state.admission.count)


def create_app(settings: Settings | None = None, resources: Resources | None = None) -> FastAPI:
    """Build the app. ``resources`` already loaded (by ``evpr serve``) are used as they are;
    otherwise the directories in ``settings`` are loaded at start-up (lifespan), and a failure
    leaves the app alive but not ready (``/readyz`` 503 with the reason)."""
    settings = settings or Settings()
    holder = ResourceHolder()
    metrics = Metrics()
    sequence_params = SequenceParams.from_dict(settings.sequence_params)  # EvprError if bad
    sessions, recordings = stores(settings)
    metrics.local.register(SessionCollector(sessions))
    if resources is not None:
        holder.set(resources)
        metrics.loaded(resources)

    app = FastAPI(title="evpr", version=__version__, lifespan=lifespan)
    app.state.settings = settings
    app.state.holder = holder
    app.state.metrics = metrics
    app.state.admission = Admission(settings.max_queue)
    app.state.sessions = sessions
    app.state.limiter = None  # the lifespan's, else the first request's (localize_api)
    app.state.recordings = recordings
    app.state.samples = DatasetSamples(settings.dataset_dir) if settings.dataset_dir else None
    app.state.sequence_params = sequence_params
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_middleware(RequestIdMiddleware)  # outermost: the id covers every log line
    app.include_router(sessions_router)
    app.include_router(images_router)
    app.include_router(sources_router)
    app.include_router(viewer_router)
    app.mount("/ui/static", static_files, name="static")
    app.include_router(operations_router)
    app.include_router(localize_router)
    app.include_router(admin_router)
    app.add_exception_handler(HTTPException, http_error)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(Exception, internal_error)
    return app
