"""Operational routes (routers): probes, metrics, the service's description and reloads.

| route | what |
|---|---|
| ``GET /healthz`` | liveness: the process answers |
| ``GET /readyz`` | readiness: 200 with the model and index, else 503 with the reason |
| ``GET /metrics`` | Prometheus text exposition (``service.metrics``) |
| ``GET /info`` | version, models, index, frame parameters, limits and defaults |
| ``POST /admin/reload`` | load a new models/index pair, then swap it in (behind the API key) |

``router`` holds the first four, ``admin_router`` the reload: ``create_app`` includes them on
either side of ``/localize``, the order of the OpenAPI document.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import anyio
from fastapi import APIRouter, Body
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException

from evpr import __version__
from service.deps import AuthDep, HolderDep, MetricsDep, SequenceParamsDep, SettingsDep
from service.multiproc import announce_reload
from service.options import (
    default_rerank_depth,
    default_rerank_source,
    rerank_distance_weight,
    rerank_edge_weight,
)
from service.resources import Resources
from service.schemas import ERROR_RESPONSES, ErrorOut
from service.settings import Settings, runtime_options
from service.tracking import resolve_method

#: The app's logger: these lines were written from ``service.app`` and keep its name.
log = logging.getLogger("service.app")

router = APIRouter()
admin_router = APIRouter()


class ReloadIn(BaseModel):
    """``POST /admin/reload`` body; a missing field keeps the directory in use."""

    model_config = ConfigDict(extra="forbid")
    models_dir: Path | None = None
    index_dir: Path | None = None


@router.get("/healthz")
async def healthz() -> dict:
    """Liveness: the process answers."""
    return {"status": "alive", "version": __version__}


@router.get("/readyz")
async def readyz(holder: HolderDep):
    """Readiness: 200 when models and index are loaded and agree, else 503 with the reason."""
    res = holder.get()
    if res is None:
        return JSONResponse({"ready": False, "reason": holder.reason}, status_code=503)
    return {"ready": True, "model": res.models_dir.name, "index": res.index_info()["id"]}


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}}},
)
async def metrics_route(m: MetricsDep):
    """Prometheus text exposition."""
    return Response(m.exposition(), media_type=CONTENT_TYPE_LATEST)


def _defaults(s: Settings, res: Resources | None, sequence_params: dict) -> dict:
    """``/info``'s ``defaults``: what a request that sets no option gets."""
    rerank, rerank_from = default_rerank_source(s, res)
    return {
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
        "sequence_params": sequence_params,
    }


@router.get("/info")
async def info(holder: HolderDep, s: SettingsDep, params: SequenceParamsDep) -> dict:
    """Version, models, index, frame parameters and limits."""
    res = holder.get()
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
        "defaults": _defaults(s, res, params.to_dict()),
        "auth": bool(s.api_key),
        "viewer": {
            "dataset": str(s.dataset_dir) if s.dataset_dir else None,
            "results": str(s.results_file) if s.results_file else None,
        },
    }


@admin_router.post(
    "/admin/reload",
    responses={**ERROR_RESPONSES, 400: {"model": ErrorOut, "description": "the body is not JSON"}},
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
        raise HTTPException(422, "reload needs models_dir and index_dir (none configured)")
    try:
        new = await anyio.to_thread.run_sync(
            lambda: holder.reload(models_dir, index_dir, **runtime_options(s))
        )
    except Exception as exc:  # EvprError, or anything a broken directory raises
        m.reloads.labels("refused").inc()
        log.warning("reload of %s, %s refused: %s", models_dir, index_dir, exc)
        kept = "the current models and index stay" if cur else "still not ready"
        raise HTTPException(409, f"reload refused ({kept}): {exc}") from None
    m.reloads.labels("ok").inc()
    m.loaded(new)
    if s.shared_dir:  # the other processes follow (service.multiproc)
        announce_reload(s.shared_dir, models_dir, index_dir)
    return {"reloaded": True, "model": new.model_info(), "index": new.index_info()}
