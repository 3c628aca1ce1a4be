"""Request ids and structured JSON logs (#15)."""

from __future__ import annotations

import io
import json
import logging
import re

import anyio
from fastapi.testclient import TestClient
from svc_helpers import octet

from service.logs import (
    ACCESS_LOGGER,
    REQUEST_ID,
    JsonFormatter,
    RequestIdFilter,
    TextFormatter,
    log_config,
)


def _capture(name: str, formatter: logging.Formatter) -> tuple[io.StringIO, logging.Handler]:
    buf = io.StringIO()
    h = logging.StreamHandler(buf)
    h.addFilter(RequestIdFilter())
    h.setFormatter(formatter)
    logger = logging.getLogger(name)
    logger.addHandler(h)
    logger.setLevel(logging.INFO)
    return buf, h


def test_request_ids_are_returned_and_logged(make_app, window):
    buf, h = _capture(ACCESS_LOGGER, JsonFormatter())
    try:
        with TestClient(make_app()) as c:
            given = c.get("/healthz", headers={"X-Request-ID": "robot-7.req_1"})
            fresh = c.get("/healthz")
            bad = c.get("/healthz", headers={"X-Request-ID": "no spaces allowed"})
            req = octet(window)
            req["headers"] = {**req["headers"], "X-Request-ID": "loc-1"}
            loc = c.post("/localize", **req)
            err = c.post("/localize", **octet(window, top_k=0))
    finally:
        logging.getLogger(ACCESS_LOGGER).removeHandler(h)
    assert given.headers["x-request-id"] == "robot-7.req_1"
    assert re.fullmatch(r"[0-9a-f]{16}", fresh.headers["x-request-id"])
    assert re.fullmatch(r"[0-9a-f]{16}", bad.headers["x-request-id"])
    assert loc.headers["x-request-id"] == "loc-1" and err.status_code == 422
    assert re.fullmatch(r"[0-9a-f]{16}", err.headers["x-request-id"])  # errors carry one too
    lines = [json.loads(line) for line in buf.getvalue().splitlines()]
    by_id = {line["request_id"]: line for line in lines}
    line = by_id["loc-1"]
    assert line["logger"] == ACCESS_LOGGER and line["level"] == "info"
    assert (line["method"], line["path"], line["status"]) == ("POST", "/localize", 200)
    assert line["ms"] > 0 and line["ts"].endswith("+00:00")
    assert by_id[err.headers["x-request-id"]]["status"] == 422


def test_worker_threads_log_with_the_request_id():
    """anyio copies the request's context into the worker thread that computes it."""
    buf, h = _capture("service.test_thread", JsonFormatter())

    async def request():
        REQUEST_ID.set("thread-1")
        await anyio.to_thread.run_sync(lambda: logging.getLogger("service.test_thread").info("hi"))

    try:
        anyio.run(request)
    finally:
        logging.getLogger("service.test_thread").removeHandler(h)
    doc = json.loads(buf.getvalue())
    assert doc["request_id"] == "thread-1" and doc["msg"] == "hi"


def test_formats_and_config():
    rec = logging.LogRecord("evpr.x", logging.ERROR, __file__, 1, "boom %d", (3,), None)
    rec.request_id = "r1"
    try:
        raise ValueError("bad")
    except ValueError:
        import sys

        rec.exc_info = sys.exc_info()
    doc = json.loads(JsonFormatter().format(rec))
    assert doc["msg"] == "boom 3" and doc["level"] == "error" and "ValueError: bad" in doc["exc"]
    assert "[r1]" in TextFormatter().format(rec)
    cfg = log_config("json", "warning")  # (not applied: it would replace pytest's handlers)
    assert cfg["handlers"]["main"]["filters"] == ["request_id"]
    assert cfg["loggers"]["evpr"]["level"] == "INFO"  # evpr's own lines whatever uvicorn's
    assert cfg["loggers"][ACCESS_LOGGER]["level"] == "WARNING"
