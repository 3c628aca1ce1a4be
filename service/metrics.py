"""Prometheus metrics of one app instance (its own registry, so several apps can coexist).

| metric | type | labels |
|---|---|---|
| ``evpr_requests_total`` | counter | ``route`` (the route template, ``unmatched`` for 404s), ``status`` |
| ``evpr_stage_seconds`` | histogram | ``stage``: queue, decode, frame, embed, search, rerank, total |
| ``evpr_events_per_query`` | histogram | events in the window used (after sensor mapping) |
| ``evpr_requests_in_flight`` | gauge | admitted ``/localize`` requests |
| ``evpr_rejected_saturated_total`` | counter | ``/localize`` answered 503 because ``max_queue`` were admitted |
| ``evpr_request_timeouts_total`` | counter | ``/localize`` answered 503 after ``EVPR_REQUEST_TIMEOUT_S`` |
| ``evpr_index_size`` | gauge | images in the loaded index |
| ``evpr_ready`` | gauge | 1 when models and index are loaded |
| ``evpr_model_info``, ``evpr_index_info`` | info | preset, backend, precision, sha256s; index dir, id, factory |
| ``evpr_reloads_total`` | counter | ``outcome``: ok, refused |

**Several processes** (``evpr serve --processes N``): the CLI sets ``PROMETHEUS_MULTIPROC_DIR``
before the workers start, so counters, histograms and gauges live in files there and
``/metrics``, answered by any one process, adds up every process's (prometheus-client's
multiprocess mode): counters and histograms summed, ``evpr_requests_in_flight`` summed over
live processes, ``evpr_index_size`` and ``evpr_ready`` the live processes' max and min. The
info metrics and the session metrics are the answering process's own (the sessions are shared,
so those are the service's).
"""

from __future__ import annotations

import os
from pathlib import Path

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    generate_latest,
    multiprocess,
)

STAGES = ("queue", "decode", "frame", "embed", "search", "rerank", "total")
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def multiprocess_dir() -> Path | None:
    """``PROMETHEUS_MULTIPROC_DIR`` when this process is one of several, else None."""
    d = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    return Path(d) if d else None


def forget_dead_processes(directory: Path) -> list[int]:
    """Remove the live-gauge files of processes that no longer exist (a worker that died and
    was replaced), so that their in-flight counts stop adding up; returns their pids."""
    dead = []
    for f in Path(directory).glob("gauge_live*_*.db"):
        pid = int(f.stem.rsplit("_", 1)[1])
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            multiprocess.mark_process_dead(pid, str(directory))
            dead.append(pid)
        except PermissionError:
            pass
    return sorted(set(dead))


class Metrics:
    """The service's metrics. ``registry`` holds the counters, histograms and gauges;
    ``local`` the info and session metrics (the same registry in a single process)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.multiprocess = multiprocess_dir()
        self.local = self.registry if self.multiprocess is None else CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "evpr_requests", "HTTP requests by route and status", ["route", "status"], registry=r
        )
        self.stage_seconds = Histogram(
            "evpr_stage_seconds",
            "Latency of each /localize stage (seconds)",
            ["stage"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.events_per_query = Histogram(
            "evpr_events_per_query",
            "Events in the window used by a /localize query",
            buckets=(100, 1_000, 5_000, 10_000, 50_000, 100_000, 500_000, 1_000_000, 5_000_000),
            registry=r,
        )
        self.in_flight = Gauge(
            "evpr_requests_in_flight",
            "Admitted /localize requests",
            registry=r,
            multiprocess_mode="livesum",
        )
        self.rejected = Counter(
            "evpr_rejected_saturated",
            "/localize requests refused with 503 (max_queue admitted)",
            registry=r,
        )
        self.timeouts = Counter(
            "evpr_request_timeouts",
            "/localize requests answered 503 after EVPR_REQUEST_TIMEOUT_S",
            registry=r,
        )
        self.index_size = Gauge(
            "evpr_index_size", "Images in the loaded index", registry=r, multiprocess_mode="livemax"
        )
        self.ready = Gauge(
            "evpr_ready",
            "1 when models and index are loaded",
            registry=r,
            multiprocess_mode="livemin",
        )
        self.model_info = Info("evpr_model", "Loaded models", registry=self.local)
        self.index_info = Info("evpr_index", "Loaded index", registry=self.local)
        self.reloads = Counter("evpr_reloads", "Reloads by outcome", ["outcome"], registry=r)

    def exposition(self) -> bytes:
        """The Prometheus text of every metric (of every process, with several)."""
        if self.multiprocess is None:
            return generate_latest(self.registry)
        merged = CollectorRegistry()
        multiprocess.MultiProcessCollector(merged, path=str(self.multiprocess))
        return generate_latest(merged) + generate_latest(self.local)

    def loaded(self, res) -> None:
        """Record a newly loaded :class:`service.resources.Resources`."""
        self.ready.set(1)
        self.index_size.set(len(res.index))
        info = res.model_info()
        flat = {k: str(v) for k, v in info.items() if not isinstance(v, dict)}
        for name, sha in (info.get("files") or {}).items():
            flat["sha256_" + name.removesuffix(".onnx").replace(".", "_")] = str(sha)
        self.model_info.info(flat)
        self.index_info.info({k: str(v) for k, v in res.index_info().items()})

    def observe(self, timings_ms: dict[str, float], events: int) -> None:
        """Record one answered ``/localize`` (stage timings in ms, events used)."""
        for stage in STAGES:
            if stage in timings_ms:
                self.stage_seconds.labels(stage).observe(timings_ms[stage] / 1e3)
        self.events_per_query.observe(events)


class MetricsMiddleware:
    """Pure ASGI middleware counting every HTTP request by route template and status."""

    def __init__(self, app, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500  # unless a response starts

        async def send_status(message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(route, str(status)).inc()
