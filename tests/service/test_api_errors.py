"""Every way a request can be wrong: a 4xx with a JSON ``detail`` that names the problem."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import OCTET, encode, json_body, npy_bytes, octet

from evpr.events.readers import encode_evt2, encode_evt3
from evpr.events.types import EVENT_DTYPE, EventStream


def _detail(r, status: int, *words: str) -> str:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    detail = r.json()["detail"]
    assert isinstance(detail, str)
    for w in words:
        assert w.lower() in detail.lower(), detail
    return detail


# --- 413 -----------------------------------------------------------------------------------
def test_413_body_too_large_declared_and_streamed(make_app, window):
    with TestClient(make_app(max_body_bytes=1024)) as c:
        args = octet(window)
        assert len(args["content"]) > 1024
        _detail(c.post("/localize", **args), 413, "exceeds the limit of 1024 bytes")
        body = args.pop("content")

        def chunks():  # no Content-Length: the limit holds while streaming
            for i in range(0, len(body), 500):
                yield body[i : i + 500]

        _detail(c.post("/localize", content=chunks(), **args), 413, "limit of 1024 bytes")


@pytest.mark.parametrize("kind", ["json", "x-npy", "octet-stream", "x-evt3+header", "x-evt2"])
def test_413_too_many_events(make_app, window, kind):
    with TestClient(make_app(max_events=10)) as c:
        r = c.post("/localize", **encode(window, kind))
        _detail(r, 413, f"{len(window)} events exceed the limit of 10")


def test_413_a_window_too_dense(make_app, window):
    """EVPR_MAX_EVENTS_PER_S: the chosen window's events over its length (#15)."""
    t_end = int(window.t_last_us)
    n = int(((window.events["t"] > t_end - 25_000) & (window.events["t"] <= t_end)).sum())
    rate = n / 0.025
    with TestClient(make_app(max_events_per_s=rate * 0.9)) as c:
        r = c.post("/localize", **octet(window, t_end_us=t_end))
        _detail(r, 413, "events/s", "EVPR_MAX_EVENTS_PER_S")
        # the fixture holds 25 ms of events: over a 50 ms window they are half the rate
        assert c.post("/localize", **octet(window, t_end_us=t_end, window_ms=50)).status_code == 200
    with TestClient(make_app(max_events_per_s=rate * 1.1)) as c:
        assert c.post("/localize", **octet(window, t_end_us=t_end)).status_code == 200


# --- 415 -----------------------------------------------------------------------------------
@pytest.mark.parametrize("ctype", ["text/plain", "application/x-evt4", None])
def test_415_unknown_content_type(client, window, ctype):
    args = octet(window)
    args["headers"] = {"content-type": ctype} if ctype else {}
    _detail(client.post("/localize", **args), 415, "unsupported content-type", "x-evt3")


# --- 422: bodies ---------------------------------------------------------------------------
def test_422_empty_body(client):
    r = client.post(
        "/localize", content=b"", params={"width": 8, "height": 8}, headers={"content-type": OCTET}
    )
    _detail(r, 422, "empty request body")


@pytest.mark.parametrize(
    "body, words",
    [
        (b"{not json", ["malformed json"]),
        (b"[1, 2]", ["invalid request field"]),
        (b'{"events": {"x": [], "y": [], "t": [], "p": []}}', ["sensor", "field required"]),
        (
            b'{"sensor": {"width": 8, "height": 8}, "events": {"x": ["a"], "y": [1], "t": [1], "p": [1]}}',
            ["events.x.0"],
        ),
        (
            b'{"sensor": {"width": 8, "height": 8}, "events": {"x": [1, 2], "y": [1], "t": [1], "p": [1]}}',
            ["differ in length"],
        ),
        (
            b'{"sensor": {"width": 8, "height": 8}, "events": {"x": [1], "y": [1], "t": [1], "p": [1]}, "topk": 3}',
            ["topk", "extra"],
        ),
        (
            b'{"sensor": {"width": 0, "height": 8}, "events": {"x": [], "y": [], "t": [], "p": []}}',
            ["sensor.width"],
        ),
    ],
)
def test_422_malformed_json(client, body, words):
    r = client.post("/localize", content=body, headers={"content-type": "application/json"})
    _detail(r, 422, *words)


def test_422_empty_events(client):
    body = {"sensor": {"width": 8, "height": 8}, "events": {"x": [], "y": [], "t": [], "p": []}}
    _detail(client.post("/localize", json=body), 422, "no events")
    empty = np.empty(0, EVENT_DTYPE)
    args = {"params": {"width": 8, "height": 8}, "headers": {"content-type": "application/x-npy"}}
    _detail(client.post("/localize", content=npy_bytes(empty), **args), 422, "no events")


def test_422_out_of_sensor_events(client, window):
    w, h = window.width, window.height
    ev = window.events.copy()
    ev["x"][3] = w  # one column too far
    bad = EventStream(ev, w, h)
    for kind in ("json", "x-npy", "octet-stream"):
        r = client.post("/localize", **encode(bad, kind))
        _detail(r, 422, "outside the", f"{w}x{h}")
    # a geometry that the events do not fit
    r = client.post("/localize", **octet(window) | {"params": {"width": 4, "height": 4}})
    _detail(r, 422, "outside the 4x4 sensor")
    # wide integers that would wrap around in uint16 are caught before packing
    wide = np.zeros(3, dtype=[("x", "<i4"), ("y", "<i4"), ("t", "<i8"), ("p", "u1")])
    wide["x"] = [1, 65536 + 2, 3]
    wide["t"] = [1, 2, 3]
    r = client.post(
        "/localize",
        content=npy_bytes(wide),
        params={"width": 8, "height": 8},
        headers={"content-type": "application/x-npy"},
    )
    _detail(r, 422, "x=65538")
    wide["x"] = [1, -1, 3]
    r = client.post(
        "/localize",
        content=npy_bytes(wide),
        params={"width": 8, "height": 8},
        headers={"content-type": "application/x-npy"},
    )
    _detail(r, 422, "negative x")
    body = json_body(window)
    body["events"]["y"][0] = -5
    _detail(client.post("/localize", json=body), 422, "negative y")


def test_422_unsorted_events(client, window):
    ev = window.events.copy()
    ev["t"][[0, -1]] = ev["t"][[-1, 0]]
    bad = EventStream(ev, window.width, window.height)
    for kind in ("json", "x-npy", "octet-stream"):
        _detail(client.post("/localize", **encode(bad, kind)), 422, "timestamps decrease")


def test_422_bad_binary_bodies(client, window):
    geo = {"width": window.width, "height": window.height}
    r = client.post("/localize", content=b"\x01" * 27, params=geo, headers={"content-type": OCTET})
    _detail(r, 422, "27 bytes", "13-byte")
    r = client.post(
        "/localize",
        content=b"garbage!" * 8,
        params=geo,
        headers={"content-type": "application/x-npy"},
    )
    _detail(r, 422, "not a valid .npy")
    plain = np.arange(12, dtype=np.int64)
    r = client.post(
        "/localize",
        content=npy_bytes(plain),
        params=geo,
        headers={"content-type": "application/x-npy"},
    )
    _detail(r, 422, "structured")
    r = client.post(
        "/localize", content=npy_bytes(window.events), headers={"content-type": "application/x-npy"}
    )
    _detail(r, 422, "query parameters width and height")


def test_422_bad_raw_chunks(client, window):
    w, h = window.width, window.height
    ev = window.events
    no_header = encode_evt3(ev, w, h, header=False)
    # half a geometry in the query
    r = client.post(
        "/localize",
        content=no_header,
        params={"width": w},
        headers={"content-type": "application/x-evt3"},
    )
    _detail(r, 422, "both")
    # an EVT 2.0 chunk sent as EVT 3.0
    r = client.post(
        "/localize", content=encode_evt2(ev, w, h), headers={"content-type": "application/x-evt3"}
    )
    _detail(r, 422, "evt2")
    # the query geometry contradicts the header's
    r = client.post(
        "/localize",
        content=encode_evt3(ev, w, h),
        params={"width": w + 10, "height": h},
        headers={"content-type": "application/x-evt3"},
    )
    _detail(r, 422, f"{w}x{h}")


def test_raw_chunks_without_geometry_are_answered(client, window):
    """No geometry in the query or a geometry line (#15): the sensor the header's plugin name
    names, else the events' bounds (a 346x260 sensor's events: 640x480, the smallest Prophesee
    sensor holding them); the events are mapped onto the model grid either way."""
    no_header = encode_evt3(window.events, window.width, window.height, header=False)
    for body in (no_header, b"% evt 3.0\n% end\n" + no_header):
        r = client.post("/localize", content=body, headers={"content-type": "application/x-evt3"})
        assert r.status_code == 200, r.text
        assert r.json()["window"]["events_received"] == len(window)
    named = b"% evt 3.0\n% plugin_name hal_plugin_gen41_evk3\n% system_ID 48\n% end\n"
    r = client.post(
        "/localize", content=named + no_header, headers={"content-type": "application/x-evt3"}
    )
    assert r.status_code == 200, r.text


# --- 422: window and options ---------------------------------------------------------------
def test_422_empty_window(client, window):
    t0 = int(window.events["t"][0])
    r = client.post("/localize", **octet(window, t_end_us=t0 - 1_000_000))
    _detail(r, 422, "no usable events in the window")


@pytest.mark.parametrize(
    "params, words",
    [
        ({"top_k": 0}, ["top_k"]),
        ({"top_k": "abc"}, ["top_k"]),
        ({"top_k": 100_000}, ["top_k", "limit"]),
        ({"rerank_depth": 0}, ["rerank_depth"]),
        ({"rerank": "maybe"}, ["rerank"]),
        ({"window_ms": -1}, ["window_ms"]),
        ({"window_ms": 1e9}, ["window_ms"]),
        ({"t_end_us": "soon"}, ["t_end_us"]),
        ({"return_frame": "please"}, ["return_frame"]),
        ({"width": "wide"}, ["width"]),
        ({"height": 0}, ["height"]),
    ],
)
def test_422_bad_options(client, window, params, words):
    args = octet(window)
    args["params"] = {**args["params"], **params}
    _detail(client.post("/localize", **args), 422, *words)


def test_422_bad_json_options(client, window):
    _detail(client.post("/localize", json=json_body(window, top_k=-3)), 422, "top_k")
    _detail(client.post("/localize", json=json_body(window, rerank="x")), 422, "rerank")


def test_422_unknown_query_parameters(client, window):
    args = octet(window)
    args["params"] = {**args["params"], "topk": 3, "foo": 1}
    _detail(client.post("/localize", **args), 422, "unknown query parameter", "foo", "topk")


def test_404_and_405_are_json(client):
    assert client.get("/nope").status_code == 404
    assert client.get("/localize").status_code == 405
    assert "detail" in client.get("/nope").json()


def test_408_when_the_body_is_too_slow(make_app, window):
    import asyncio

    import httpx

    app = make_app(body_timeout_s=0.2)
    body = octet(window)

    async def trickle():
        yield body["content"][:100]
        await asyncio.sleep(2)
        yield body["content"][100:]

    async def run():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://svc") as c:
            args = {k: v for k, v in body.items() if k != "content"}
            return await c.post("/localize", content=trickle(), **args)

    r = asyncio.run(run())
    _detail(r, 408, "did not arrive within 0.2 s")
