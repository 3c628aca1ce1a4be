"""``evpr.client``: typed results, options and errors, sync and async, against the real app
(FastAPI ``TestClient`` and ``httpx.ASGITransport``; no mocked service)."""

from __future__ import annotations

import asyncio

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from evpr.client import AsyncLocalizer, Localizer, LocalizerError, LocalizeResult, Location, Match
from evpr.core.errors import EventValidationError, EvprError
from evpr.events.types import EVENT_DTYPE, EventStream

URL = "http://testserver"
KEY = "k3y"


@pytest.fixture
def loc(app):
    with TestClient(app, base_url=URL) as tc, Localizer(URL, api_key=KEY, client=tc) as loc:
        yield loc


def _raw(app, stream: EventStream, **params) -> dict:
    with TestClient(app, base_url=URL) as tc:
        r = tc.post(
            "/localize",
            content=np.ascontiguousarray(stream.events, EVENT_DTYPE).tobytes(),
            params={"width": stream.width, "height": stream.height, **params},
            headers={"content-type": "application/octet-stream", "authorization": f"Bearer {KEY}"},
        )
    assert r.status_code == 200, r.text
    return r.json()


def test_sync_localize_returns_typed_results(loc, app, query):
    res = loc.localize(query, top_k=4)
    assert isinstance(res, LocalizeResult)
    assert isinstance(res.location, Location) and all(isinstance(m, Match) for m in res.matches)
    raw = _raw(app, query, top_k=4)
    assert [m.id for m in res.matches] == [m["id"] for m in raw["matches"]]
    assert [m.rank for m in res.matches] == [1, 2, 3, 4]
    assert res.matches[0].lat == raw["matches"][0]["lat"]
    assert res.location.lat == pytest.approx(raw["location"]["lat"])
    assert res.location.p_correct == pytest.approx(raw["location"]["p_correct"])
    assert (res.fix.fix, res.fix.threshold) == (raw["fix"], raw["fix_threshold"])
    assert res.window["events"] == len(query)
    assert res.model["files"] == raw["model"]["files"] and res.index["count"] >= 4
    assert res.frame_png is None
    assert loc.ready() and loc.health()["status"] == "alive"
    assert loc.info()["index"]["count"] == res.index["count"]


def test_sync_plain_array_with_sensor_and_options(loc, query):
    res = loc.localize(
        query.events, (query.width, query.height), top_k=2, rerank=False, return_frame=True
    )
    assert len(res.matches) == 2 and res.matches[0].rerank_score is None
    d = [m.retrieval_distance for m in res.matches]
    assert d == sorted(d)
    img = cv2.imdecode(np.frombuffer(res.frame_png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.ndim == 2 and img.dtype == np.uint8 and img.min() == 0
    t_end = int(query.events["t"][-1]) - 2_000
    res = loc.localize(query, t_end_us=t_end, window_ms=10)
    assert (res.window["t_start_us"], res.window["t_end_us"]) == (t_end - 10_000, t_end)


def test_service_errors_become_localizer_errors(app, loc, query):
    with pytest.raises(LocalizerError) as err:
        loc.localize(query, top_k=0)
    assert err.value.status == 422 and "top_k" in err.value.detail
    with TestClient(app, base_url=URL) as tc, Localizer(URL, api_key="bad", client=tc) as bad:
        with pytest.raises(LocalizerError) as err:
            bad.localize(query)
        assert err.value.status == 401 and err.value.detail == "wrong API key"
        assert bad.ready()  # health endpoints need no key


def test_client_side_checks_fail_before_sending(loc, query):
    with pytest.raises(EvprError, match="unknown localize options: topk"):
        loc.localize(query, topk=3)
    with pytest.raises(EvprError, match="sensor geometry"):
        loc.localize(query.events)
    with pytest.raises(EventValidationError, match="outside"):
        loc.localize(query.events, (4, 4))


def test_async_localize_concurrently(app, query):
    expected = _raw(app, query, top_k=3)

    async def run():
        transport = httpx.ASGITransport(app=app)
        async with AsyncLocalizer(URL, api_key=KEY, transport=transport) as aloc:
            results = await asyncio.gather(*(aloc.localize(query, top_k=3) for _ in range(3)))
            assert await aloc.ready()
            assert (await aloc.health())["status"] == "alive"
            info = await aloc.info()
            with pytest.raises(LocalizerError) as err:
                await aloc.localize(query, window_ms=-1)
            assert err.value.status == 422
        return results, info

    results, info = asyncio.run(run())
    for res in results:
        assert [m.id for m in res.matches] == [m["id"] for m in expected["matches"]]
    assert info["ready"] is True


def test_unreachable_service_raises_transport_error(query):
    from service.runner import free_port

    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    with Localizer(url, timeout=2) as loc, pytest.raises(httpx.TransportError):
        loc.localize(query)


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--top-k", "0"], "--top-k"),
        (["--window-ms", "-5"], "--window-ms"),
        (["--fix-threshold", "1.5"], "--fix-threshold"),
    ],
)
def test_cli_bad_numbers_are_named(flags, words, tmp_path, capsys):
    """Checked before the file is read or the service is called."""
    from evpr.cli import main

    assert main(["localize", str(tmp_path / "any.npy"), *flags]) != 0
    assert words in capsys.readouterr().err
