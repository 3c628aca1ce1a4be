"""The routes' injected dependencies run on the event loop, not in the thread pool.

FastAPI runs a plain ``def`` dependency in its thread pool: one thread round trip per
dependency per request (four on ``/localize``), which ``benchmarks/bench_http_floor.py``
measures at 0.3-0.4 ms a request on 2 cores. The dependencies only read ``app.state`` and
headers, so they are ``async def``.
"""

from __future__ import annotations

import inspect

from fastapi.routing import APIRoute

from service.app import create_app
from service.settings import Settings


def _calls(dependant):
    for dep in dependant.dependencies:
        yield dep.call
        yield from _calls(dep)


def _api_routes(routes):
    """The API routes, those of included routers too (newer FastAPI keeps an included router as
    one entry of ``app.routes``, its routes under ``original_router``)."""
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        elif hasattr(route, "original_router"):
            yield from _api_routes(route.original_router.routes)


def test_every_route_dependency_is_async():
    app = create_app(Settings(shared_dir=None))
    routes = list(_api_routes(app.routes))
    assert any(r.path == "/localize" for r in routes)
    seen = set()
    for route in routes:
        for call in _calls(route.dependant):
            seen.add(call.__name__)
            assert inspect.iscoroutinefunction(call), (
                f"{route.path}: dependency {call.__name__} is a plain def, so every request "
                "hops to the thread pool for it; make it async def"
            )
    assert {"require_key", "require_resources", "get_settings", "get_metrics"} <= seen
