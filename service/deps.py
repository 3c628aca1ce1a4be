"""Dependencies injected into the routes with ``Annotated[..., Depends(...)]``."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from evpr.sequence import SequenceParams
from service.metrics import Metrics
from service.resources import ResourceHolder, Resources
from service.settings import Settings


async def get_settings(request: Request) -> Settings:
    """The service's settings (``app.state.settings``)."""
    return request.app.state.settings


async def get_holder(request: Request) -> ResourceHolder:
    """The holder of the current models and index (``app.state.holder``)."""
    return request.app.state.holder


async def get_metrics(request: Request) -> Metrics:
    """This app's Prometheus metrics (``app.state.metrics``)."""
    return request.app.state.metrics


async def get_sequence_params(request: Request) -> SequenceParams:
    """The sequence matchers' parameters, parsed from EVPR_SEQUENCE_PARAMS at start-up."""
    return request.app.state.sequence_params


SettingsDep = Annotated[Settings, Depends(get_settings)]
HolderDep = Annotated[ResourceHolder, Depends(get_holder)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
SequenceParamsDep = Annotated[SequenceParams, Depends(get_sequence_params)]


_CHALLENGE = {"WWW-Authenticate": "Bearer"}


async def require_key(request: Request, settings: SettingsDep) -> None:
    """401 unless the request carries ``Authorization: Bearer <EVPR_API_KEY>`` (when one is set)."""
    if not settings.api_key:
        return
    auth = request.headers.get("authorization", "")
    scheme, _, token = auth.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(
            401, "missing API key: send 'Authorization: Bearer <key>'", headers=_CHALLENGE
        )
    if not hmac.compare_digest(token.strip().encode(), settings.api_key.encode()):
        raise HTTPException(401, "wrong API key", headers=_CHALLENGE)


async def require_resources(holder: HolderDep) -> Resources:
    """The current models and index (a request keeps this reference to its end), else 503."""
    res = holder.get()
    if res is None:
        raise HTTPException(503, f"not ready: {holder.reason}")
    return res


AuthDep = Depends(require_key)
ResourcesDep = Annotated[Resources, Depends(require_resources)]
