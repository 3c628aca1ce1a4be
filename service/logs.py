"""Structured logs and request ids.

Every HTTP request gets an id: the client's ``X-Request-ID`` when it is 1-64 characters of
``A-Z a-z 0-9 . _ -``, else a fresh one. It is returned in the ``X-Request-ID`` response
header and carried by every log line written while the request is handled (worker threads
included: anyio copies the context into them). One access line per request gives method,
path, status and milliseconds.

``EVPR_LOG_FORMAT=json`` (the default) writes one JSON object a line: ``ts`` (UTC ISO 8601),
``level``, ``logger``, ``msg``, ``request_id`` (when there is one), the access fields, and
``exc`` for a traceback. ``text`` writes the same, readable.
"""

from __future__ import annotations

import contextvars
import json
import logging
import os
import re
import time
import uuid
from datetime import datetime, timezone

REQUEST_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "evpr_request_id", default=None
)
_VALID_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
HEADER = "x-request-id"
ACCESS_LOGGER = "evpr.access"
_FIELDS = ("method", "path", "status", "ms")


class RequestIdFilter(logging.Filter):
    """Adds ``record.request_id`` (None outside a request)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = REQUEST_ID.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object a line."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "ts": datetime.fromtimestamp(record.created, timezone.utc).isoformat(
                timespec="milliseconds"
            ),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        rid = getattr(record, "request_id", None)
        if rid:
            doc["request_id"] = rid
        for key in _FIELDS:
            if hasattr(record, key):
                doc[key] = getattr(record, key)
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


class TextFormatter(logging.Formatter):
    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s%(rid)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        rid = getattr(record, "request_id", None)
        record.rid = f" [{rid}]" if rid else ""
        return super().format(record)


def log_config(fmt: str = "json", level: str = "info") -> dict:
    """A ``logging.config.dictConfig`` for uvicorn and the evpr loggers (pass it to
    ``uvicorn.run(log_config=...)``). ``level`` (``--log-level``) sets uvicorn's and the access
    lines'; evpr's own lines (loading, reloads, errors, shutdown) are written from info up."""
    formatter = {"()": JsonFormatter} if fmt == "json" else {"()": TextFormatter}
    handler = {
        "class": "logging.StreamHandler",
        "formatter": "main",
        "filters": ["request_id"],
        "stream": "ext://sys.stderr",
    }
    lvl = level.upper()
    ours = "DEBUG" if lvl in ("DEBUG", "TRACE") else "INFO"  # evpr's own lines: info and up
    logger = lambda lv: {"handlers": ["main"], "level": lv, "propagate": False}  # noqa: E731
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "filters": {"request_id": {"()": RequestIdFilter}},
        "formatters": {"main": formatter},
        "handlers": {"main": handler},
        "loggers": {
            "uvicorn": logger(lvl if lvl != "TRACE" else "DEBUG"),
            "uvicorn.error": logger(lvl if lvl != "TRACE" else "DEBUG"),
            ACCESS_LOGGER: logger(lvl if lvl != "TRACE" else "DEBUG"),  # follows --log-level
            "evpr": logger(ours),
            "service": logger(ours),
            "uvicorn.access": {"handlers": [], "level": "WARNING", "propagate": False},
        },
    }


#: the serving process's pid, on every response (which of ``--processes N`` answered)
PROCESS_HEADER = b"x-evpr-process"
_PID = str(os.getpid()).encode()


class RequestIdMiddleware:
    """Pure ASGI: sets the request id, returns it (and the process id) as headers, writes the
    access line."""

    def __init__(self, app) -> None:
        self.app = app
        self.log = logging.getLogger(ACCESS_LOGGER)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers") or ()).get(HEADER.encode(), b"").decode("latin-1")
        rid = given if _VALID_ID.match(given) else uuid.uuid4().hex[:16]
        token = REQUEST_ID.set(rid)
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = [h for h in message.get("headers", []) if h[0].lower() != HEADER.encode()]
                headers += [(HEADER.encode(), rid.encode()), (PROCESS_HEADER, _PID)]
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            ms = round((time.perf_counter() - t0) * 1e3, 2)
            extra = {"method": scope.get("method"), "path": scope.get("path"), "status": status}
            self.log.info(
                "%s %s %d %.2f ms",
                extra["method"],
                extra["path"],
                status,
                ms,
                extra={**extra, "ms": ms},
            )
            REQUEST_ID.reset(token)
