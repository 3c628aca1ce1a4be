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
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info

STAGES = ("queue", "decode", "frame", "embed", "search", "rerank", "total")
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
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
        self.in_flight = Gauge("evpr_requests_in_flight", "Admitted /localize requests", registry=r)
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
        self.index_size = Gauge("evpr_index_size", "Images in the loaded index", registry=r)
        self.ready = Gauge("evpr_ready", "1 when models and index are loaded", registry=r)
        self.model_info = Info("evpr_model", "Loaded models", registry=r)
        self.index_info = Info("evpr_index", "Loaded index", registry=r)
        self.reloads = Counter("evpr_reloads", "Reloads by outcome", ["outcome"], registry=r)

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
