"""Typed client of ``POST /localize`` and the health endpoints.

Events travel as ``application/octet-stream``: the canonical 13-byte little-endian records of
:data:`evpr.events.EVENT_DTYPE` (``u16 x, u16 y, i64 t [us], u8 p``), the geometry and the
options as query parameters (see ``docs/service.md``).
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field, fields
from typing import Any

import httpx
import numpy as np

from evpr.client.errors import LocalizerError
from evpr.client.track import track
from evpr.core.errors import EvprError
from evpr.events.types import EVENT_DTYPE, EventStream, validate_events

_OPTIONS = (
    "top_k",
    "rerank",
    "rerank_depth",
    "t_end_us",
    "window_ms",
    "return_frame",
    "windows_ms",
    "session",
    "sequence",
    "sequence_method",
    "fix_threshold",
)


@dataclass(frozen=True)
class Match:
    rank: int
    id: str
    lat: float
    lon: float
    retrieval_distance: float
    rerank_score: float | None = None
    timestamp: int | float | str | None = None
    path: str | None = None
    edge_cost: float | None = None  # the edge check's cost (px) when re-ranking used it


@dataclass(frozen=True)
class Location:
    lat: float
    lon: float
    confidence: float
    support: int
    #: calibrated probability that the estimate is within 35 m (None: uncalibrated models)
    p_correct: float | None = None


@dataclass(frozen=True)
class Fix:
    """Whether an answer is a fix: ``p_correct >= threshold`` (docs/confidence.md)."""

    fix: bool = True
    threshold: float | None = None
    reason: str | None = None

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Fix:
        """A service older than the fields answered without them: every answer a fix."""
        return cls(
            fix=bool(data.get("fix", True)),
            threshold=data.get("fix_threshold"),
            reason=data.get("fix_reason"),
        )


@dataclass(frozen=True)
class SequenceMatch:
    rank: int
    id: str
    lat: float
    lon: float
    probability: float


@dataclass(frozen=True)
class SequenceEstimate:
    """The ``sequence`` block of an answer in a session (``docs/sequences.md``)."""

    session: str
    new: bool
    method: str
    length: int
    queries: int
    lat: float
    lon: float
    confidence: float
    matches: list[SequenceMatch]
    #: ``distance`` or ``fused``: what this query's candidates cost (a service older than the
    #: field matched on distances)
    costs: str = "distance"
    p_correct: float | None = None
    fix: Fix = field(default_factory=Fix)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SequenceEstimate:
        loc = data["location"]
        return cls(
            session=data["session"],
            new=bool(data["new"]),
            method=data["method"],
            length=int(data["length"]),
            queries=int(data["queries"]),
            lat=float(loc["lat"]),
            lon=float(loc["lon"]),
            confidence=float(loc["confidence"]),
            matches=[_known(SequenceMatch, m) for m in data["matches"]],
            costs=str(data.get("costs", "distance")),
            p_correct=loc.get("p_correct"),
            fix=Fix.from_json(data),
        )


@dataclass(frozen=True)
class LocalizeResult:
    matches: list[Match]
    location: Location
    window: dict[str, int]
    timings_ms: dict[str, float]
    model: dict[str, Any] = field(default_factory=dict)
    index: dict[str, Any] = field(default_factory=dict)
    frame_png: bytes | None = None
    sequence: SequenceEstimate | None = None
    fix: Fix = field(default_factory=Fix)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LocalizeResult:
        """Parse a ``/localize`` response (fields this client does not know are ignored)."""
        png = data.get("frame_png_base64")
        return cls(
            matches=[_known(Match, m) for m in data["matches"]],
            location=_known(Location, data["location"]),
            window=data["window"],
            timings_ms=data["timings_ms"],
            model=data.get("model", {}),
            index=data.get("index", {}),
            frame_png=base64.b64decode(png) if png else None,
            sequence=SequenceEstimate.from_json(data["sequence"]) if data.get("sequence") else None,
            fix=Fix.from_json(data),
        )


def _known(cls: type, data: dict[str, Any]) -> Any:
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names})


def _request_parts(
    events: EventStream | np.ndarray, sensor: tuple[int, int] | None, options: dict[str, Any]
) -> tuple[bytes, dict[str, Any]]:
    if isinstance(events, EventStream):
        sensor = sensor or (events.width, events.height)
        events = events.events
    if sensor is None:
        raise EvprError("the sensor geometry (width, height) is needed with a plain event array")
    width, height = int(sensor[0]), int(sensor[1])
    events = validate_events(np.asarray(events), width, height)
    unknown = set(options) - set(_OPTIONS)
    if unknown:
        raise EvprError(f"unknown localize options: {', '.join(sorted(unknown))}")
    params: dict[str, Any] = {"width": width, "height": height}
    for k, v in options.items():
        if v is None:
            continue
        if isinstance(v, bool):
            params[k] = str(v).lower()
        elif isinstance(v, (list, tuple)):
            params[k] = ",".join(f"{float(x):g}" for x in v)
        else:
            params[k] = v
    body = np.ascontiguousarray(events, dtype=EVENT_DTYPE).tobytes()
    return body, params


def _result(resp: httpx.Response) -> LocalizeResult:
    if resp.status_code != 200:
        try:
            detail = resp.json().get("detail", resp.text)
        except ValueError:
            detail = resp.text
        raise LocalizerError(resp.status_code, str(detail))
    return LocalizeResult.from_json(resp.json())


def _json(resp: httpx.Response) -> dict[str, Any]:
    if resp.status_code != 200:
        _result(resp)  # raises LocalizerError
    return resp.json()


def _headers(api_key: str | None) -> dict[str, str]:
    h = {"content-type": "application/octet-stream"}
    if api_key:
        h["authorization"] = f"Bearer {api_key}"
    return h


class Localizer:
    """Blocking client. ``Localizer(url, api_key=None).localize(events, sensor, **options)``.

    Options: ``top_k``, ``rerank``, ``rerank_depth``, ``t_end_us``, ``window_ms``, ``return_frame``,
    ``windows_ms`` (a list: a temporal-window ensemble), ``session``, ``sequence`` and
    ``sequence_method`` (sequence matching; :meth:`track` streams a whole recording).
    ``client`` is an ``httpx.Client`` to use instead of a new one (e.g. a FastAPI ``TestClient``);
    other keyword arguments go to ``httpx.Client`` (``transport``, ``verify``, ``trust_env``...).

    Raises (from every call): :class:`LocalizerError` when the service answers an error,
    ``httpx.TransportError`` when it cannot be reached.
    """

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 30.0,
        client: httpx.Client | None = None,
        **client_kw: Any,
    ) -> None:
        self.url = url.rstrip("/")
        self.api_key = api_key
        self._client = client or httpx.Client(base_url=self.url, timeout=timeout, **client_kw)

    def localize(
        self,
        events: EventStream | np.ndarray,
        sensor: tuple[int, int] | None = None,
        **options: Any,
    ) -> LocalizeResult:
        body, params = _request_parts(events, sensor, options)
        resp = self._client.post(
            self.url + "/localize", content=body, params=params, headers=_headers(self.api_key)
        )
        return _result(resp)

    def track(self, stream: EventStream, **kw: Any) -> list:
        """Stream a whole recording through one session: a list of
        :class:`evpr.client.track.TrackPoint` (arguments: :func:`evpr.client.track.track`)."""
        return track(self, stream, **kw)

    def reset_session(self, session: str) -> bool:
        """``DELETE /sessions/{session}``: True if it existed."""
        h = _headers(self.api_key)
        resp = self._client.delete(f"{self.url}/sessions/{session}", headers=h)
        if resp.status_code == 404:
            return False
        _json(resp)
        return True

    def health(self) -> dict[str, Any]:
        """``GET /healthz``."""
        return _json(self._client.get(self.url + "/healthz"))

    def ready(self) -> bool:
        """True when ``GET /readyz`` answers 200."""
        return self._client.get(self.url + "/readyz").status_code == 200

    def info(self) -> dict[str, Any]:
        """``GET /info``: version, models, index, limits."""
        return _json(self._client.get(self.url + "/info"))

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> Localizer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncLocalizer:
    """The asyncio twin of :class:`Localizer` (same arguments; methods are coroutines)."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 30.0,
        client: httpx.AsyncClient | None = None,
        **client_kw: Any,
    ) -> None:
        self.url = url.rstrip("/")
        self.api_key = api_key
        self._client = client or httpx.AsyncClient(base_url=self.url, timeout=timeout, **client_kw)

    async def localize(
        self,
        events: EventStream | np.ndarray,
        sensor: tuple[int, int] | None = None,
        **options: Any,
    ) -> LocalizeResult:
        body, params = _request_parts(events, sensor, options)
        resp = await self._client.post(
            self.url + "/localize", content=body, params=params, headers=_headers(self.api_key)
        )
        return _result(resp)

    async def health(self) -> dict[str, Any]:
        return _json(await self._client.get(self.url + "/healthz"))

    async def ready(self) -> bool:
        return (await self._client.get(self.url + "/readyz")).status_code == 200

    async def info(self) -> dict[str, Any]:
        return _json(await self._client.get(self.url + "/info"))

    async def aclose(self) -> None:
        await self._client.aclose()

    async def __aenter__(self) -> AsyncLocalizer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
