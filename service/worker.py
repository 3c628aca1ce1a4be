"""The app factory of each process of ``evpr serve --processes N``.

:mod:`service.supervisor` starts the serving processes (uvicorn's ``workers`` where
``SO_REUSEPORT`` is missing), and each calls :func:`create` (uvicorn's ``factory`` mode): the
settings come from the ``EVPR_*`` environment the CLI set
(:func:`service.multiproc.settings_env`), and the models and index load in the app's lifespan,
before the process accepts connections.
"""

from __future__ import annotations

from fastapi import FastAPI

from service.app import create_app


def create() -> FastAPI:
    return create_app()
