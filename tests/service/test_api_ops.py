"""Health, readiness, metrics, info, the API key, saturation (503) and atomic reload."""

from __future__ import annotations

import asyncio
import shutil
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import octet

import service.localize_api as localize_api
from service.app import create_app
from service.settings import Settings

KEY = "s3cret-key"


def test_healthz_readyz_info(client, resources):
    assert client.get("/healthz").json()["status"] == "alive"
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] is True
    info = client.get("/info").json()
    assert info["ready"] is True and info["reason"] is None
    assert info["model"]["preset"] == resources.models.identity["preset"]
    assert info["model"]["files"] == resources.models.identity["files"]
    # what runs: the backend and precision, and how they were chosen
    assert info["model"]["backend"] == resources.models.backend
    assert info["model"]["precision"] == resources.models.precision
    assert info["model"]["runtime"]["how"] == resources.models.selection["how"]
    assert info["index"]["count"] == len(resources.index)
    assert info["index"]["id"] == resources.index.manifest["index_id"]
    assert info["frame"]["grid"] == list(resources.frame_grid)
    assert info["frame"]["window_us"] == 25_000
    assert info["limits"]["max_queue"] == Settings().max_queue
    assert info["auth"] is False


def test_metrics_count_requests_stages_events_and_identity(client, window, resources):
    out = client.post("/localize", **octet(window)).json()
    client.post("/localize", **octet(window, top_k=0))
    client.get("/nope")
    text = client.get("/metrics").text
    assert 'evpr_requests_total{route="/localize",status="200"} 1.0' in text
    assert 'evpr_requests_total{route="/localize",status="422"} 1.0' in text
    assert 'evpr_requests_total{route="unmatched",status="404"} 1.0' in text
    for stage in ("decode", "frame", "embed", "search", "rerank", "total"):
        assert f'evpr_stage_seconds_count{{stage="{stage}"}} 1.0' in text
    assert "evpr_events_per_query_count 1.0" in text
    assert f"evpr_events_per_query_sum {float(out['window']['events'])}" in text
    assert f"evpr_index_size {float(len(resources.index))}" in text
    assert "evpr_ready 1.0" in text
    preset = resources.models.identity["preset"]
    assert f'preset="{preset}"' in text.split("evpr_model_info{", 1)[1].split("}", 1)[0]
    index_line = text.split("evpr_index_info{", 1)[1].split("}", 1)[0]
    assert f'id="{resources.index.manifest["index_id"]}"' in index_line


def test_api_key_guards_localize_and_admin_not_health(make_app, window):
    with TestClient(make_app(api_key=KEY)) as c:
        r = c.post("/localize", **octet(window))
        assert r.status_code == 401 and "missing API key" in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"
        args = octet(window)
        args["headers"]["authorization"] = "Bearer nope"
        r = c.post("/localize", **args)
        assert r.status_code == 401 and r.json()["detail"] == "wrong API key"
        args["headers"]["authorization"] = "Basic " + KEY
        assert c.post("/localize", **args).status_code == 401
        args["headers"]["authorization"] = f"Bearer {KEY}"
        assert c.post("/localize", **args).status_code == 200
        assert c.post("/admin/reload").status_code == 401
        for path in ("/healthz", "/readyz", "/metrics", "/info"):
            assert c.get(path).status_code == 200, path
        assert c.get("/info").json()["auth"] is True


def test_not_configured_is_alive_but_not_ready(window):
    with TestClient(create_app(Settings(models_dir=None, index_dir=None))) as c:
        assert c.get("/healthz").status_code == 200
        r = c.get("/readyz")
        assert r.status_code == 503 and "no models/index configured" in r.json()["reason"]
        r = c.post("/localize", **octet(window))
        assert r.status_code == 503 and r.json()["detail"].startswith("not ready")
        assert c.get("/info").json()["ready"] is False
        assert "evpr_ready 0.0" in c.get("/metrics").text


def test_readyz_503_when_the_index_does_not_match_the_models(models_dir, mismatched_index):
    app = create_app(Settings(models_dir=models_dir, index_dir=mismatched_index, ort_threads=1))
    with TestClient(app) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        reason = r.json()["reason"]
        assert "does not match" in reason and "sha256" in reason, reason
        assert c.get("/healthz").status_code == 200


class _Gate:
    """Holds ``service.localize_api.localize_with_shortlist`` in its thread until released."""

    def __init__(self, monkeypatch) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        real = localize_api.localize_with_shortlist

        def held(*args, **kw):
            self.entered.set()
            assert self.release.wait(30), "test gate never released"
            return real(*args, **kw)

        monkeypatch.setattr(localize_api, "localize_with_shortlist", held)

    async def wait_entered(self) -> None:
        for _ in range(3000):
            if self.entered.is_set():
                return
            await asyncio.sleep(0.01)
        raise AssertionError("the request never reached the pipeline")


def _async_client(app) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://svc")


def test_503_when_saturated_then_serves_again(make_app, window, monkeypatch):
    app = make_app(max_queue=1, workers=1)
    gate = _Gate(monkeypatch)

    async def scenario():
        async with _async_client(app) as c:
            first = asyncio.create_task(c.post("/localize", **octet(window)))
            await gate.wait_entered()
            r = await c.post("/localize", **octet(window))
            assert r.status_code == 503, r.text
            assert "saturated" in r.json()["detail"] and r.headers["retry-after"] == "1"
            gate.release.set()
            assert (await first).status_code == 200
            assert (await c.post("/localize", **octet(window))).status_code == 200
            text = (await c.get("/metrics")).text
            assert "evpr_rejected_saturated_total 1.0" in text
            assert 'evpr_requests_total{route="/localize",status="503"} 1.0' in text
            assert "evpr_requests_in_flight 0.0" in text

    asyncio.run(scenario())


@pytest.fixture(scope="module")
def index_copy(index_dir, tmp_path_factory):
    return shutil.copytree(index_dir, tmp_path_factory.mktemp("copy") / "index")


def test_reload_swaps_atomically_and_in_flight_requests_finish_on_the_old(
    make_app, window, index_dir, index_copy, monkeypatch
):
    app = make_app()
    gate = _Gate(monkeypatch)

    async def scenario():
        async with _async_client(app) as c:
            first = asyncio.create_task(c.post("/localize", **octet(window)))
            await gate.wait_entered()
            r = await c.post("/admin/reload", json={"index_dir": str(index_copy)})
            assert r.status_code == 200, r.text
            assert r.json()["index"]["dir"] == str(index_copy)
            gate.release.set()
            old = (await first).json()
            assert old["index"]["dir"] == str(index_dir)
            new = (await c.post("/localize", **octet(window))).json()
            assert new["index"]["dir"] == str(index_copy)
            assert [m["id"] for m in new["matches"]] == [m["id"] for m in old["matches"]]
            assert (await c.get("/info")).json()["index"]["dir"] == str(index_copy)
            assert 'evpr_reloads_total{outcome="ok"} 1.0' in (await c.get("/metrics")).text

    asyncio.run(scenario())


def test_reload_refused_keeps_the_old(make_app, window, index_dir, mismatched_index, tmp_path):
    with TestClient(make_app()) as c:
        before = c.post("/localize", **octet(window)).json()
        r = c.post("/admin/reload", json={"index_dir": str(mismatched_index)})
        assert r.status_code == 409
        assert "current models and index stay" in r.json()["detail"]
        assert "does not match" in r.json()["detail"]
        r = c.post("/admin/reload", json={"index_dir": str(tmp_path / "missing")})
        assert r.status_code == 409 and "no such index directory" in r.json()["detail"]
        r = c.post("/admin/reload", json={"index_dir": 3, "colour": "red"})
        assert r.status_code == 422
        assert c.get("/readyz").status_code == 200
        assert c.get("/info").json()["index"]["dir"] == str(index_dir)
        after = c.post("/localize", **octet(window)).json()
        assert after["matches"] == before["matches"]
        assert 'evpr_reloads_total{outcome="refused"} 2.0' in c.get("/metrics").text
        # an empty body reloads the directories in use
        r = c.post("/admin/reload")
        assert r.status_code == 200 and r.json()["index"]["dir"] == str(index_dir)


def test_a_bug_is_a_logged_json_500_and_counted(make_app, window, monkeypatch):
    def broken(*args, **kw):
        raise RuntimeError("boom")

    monkeypatch.setattr(localize_api, "localize_with_shortlist", broken)
    with TestClient(make_app(), raise_server_exceptions=False) as c:
        r = c.post("/localize", **octet(window))
        assert r.status_code == 500
        assert r.json() == {"detail": "internal error: RuntimeError"}
        assert 'evpr_requests_total{route="/localize",status="500"} 1.0' in c.get("/metrics").text
        assert "evpr_requests_in_flight 0.0" in c.get("/metrics").text


def test_default_rerank_depth_comes_from_model_json(make_app, resources):
    """Unset EVPR_DEFAULT_RERANK_DEPTH: the depth chosen on val in training (model.json)."""
    from service.app import FALLBACK_RERANK_DEPTH, default_rerank_depth
    from service.settings import Settings

    chosen = resources.models.meta.get("rerank_depth")
    assert chosen in (5, 10, 20, 30)  # the tiny checkpoint's validation chose one
    assert resources.models.rerank_depth == chosen
    with TestClient(make_app()) as c:
        assert c.get("/info").json()["defaults"]["rerank_depth"] == chosen
    with TestClient(make_app(default_rerank_depth=7)) as c:  # the operator's setting wins
        assert c.get("/info").json()["defaults"]["rerank_depth"] == 7
    assert default_rerank_depth(Settings(), None) == FALLBACK_RERANK_DEPTH


@pytest.mark.parametrize("recommended", [True, False, None])
def test_default_rerank_follows_model_json(make_app, resources, window, monkeypatch, recommended):
    """A request without ``rerank`` re-ranks as model.json recommends (re-ranking beat the
    retrieval order on val in training: ``rerank``); unknown (older models): it re-ranks.
    EVPR_DEFAULT_RERANK wins over model.json, and the request wins over both."""
    from service.app import default_rerank
    from service.settings import Settings

    monkeypatch.setitem(resources.models.meta, "rerank", recommended)
    expect = True if recommended is None else recommended
    assert resources.models.rerank_recommended is recommended
    assert default_rerank(Settings(), resources) is expect
    with TestClient(make_app(default_rerank=None)) as c:
        defaults = c.get("/info").json()["defaults"]
        assert defaults["rerank"] is expect
        assert defaults["rerank_from"] == ("fallback" if recommended is None else "model.json")
        scores = [m["rerank_score"] for m in c.post("/localize", **octet(window)).json()["matches"]]
        assert all((s is not None) == expect for s in scores)
        forced = c.post("/localize", **octet(window, rerank="true")).json()["matches"]
        assert all(m["rerank_score"] is not None for m in forced)
    with TestClient(make_app(default_rerank=not expect)) as c:  # the operator's setting wins
        defaults = c.get("/info").json()["defaults"]
        assert defaults["rerank"] is (not expect)
        assert defaults["rerank_from"] == "EVPR_DEFAULT_RERANK"


def test_rerank_order_follows_the_distance_weight(make_app, resources, window, monkeypatch):
    """Re-ranked matches are in the order of ``logit - w * retrieval_distance`` with model.json's
    ``rerank_distance_weight`` (chosen on val) unless EVPR_RERANK_DISTANCE_WEIGHT says
    otherwise: 0 is the classifier's order, a huge weight the retrieval order."""
    from evpr.core.scoring import fused_scores

    def order(c):
        return c.post("/localize", **octet(window, rerank="true", top_k="5")).json()["matches"]

    monkeypatch.setitem(resources.models.meta, "rerank_distance_weight", 0.0)
    with TestClient(make_app()) as c:
        assert c.get("/info").json()["defaults"]["rerank_distance_weight"] == 0.0
        ms = order(c)
        s = [m["rerank_score"] for m in ms]
        assert s == sorted(s, reverse=True)
    with TestClient(make_app(rerank_distance_weight=1e6)) as c:  # the operator's setting wins
        assert c.get("/info").json()["defaults"]["rerank_distance_weight"] == 1e6
        d = [m["retrieval_distance"] for m in order(c)]
        assert d == sorted(d)
    monkeypatch.setitem(resources.models.meta, "rerank_distance_weight", 2.0)
    with TestClient(make_app()) as c:
        ms = order(c)
        p = np.clip([m["rerank_score"] for m in ms], 1e-12, 1 - 1e-12)
        logit = np.log(p / (1 - p))
        f = fused_scores(logit, [m["retrieval_distance"] for m in ms], 2.0)
        assert np.all(np.diff(f) <= 1e-6)  # best fused score first


def test_openapi_schema_has_no_dangling_references(make_app):
    """Every ``$ref`` of /openapi.json resolves inside the document (pydantic's local
    ``#/$defs`` did not: a client generated from it lost the JSON body's types)."""
    with TestClient(make_app()) as c:
        doc = c.get("/openapi.json").json()

    def refs(node):
        if isinstance(node, dict):
            if "$ref" in node:
                yield node["$ref"]
            for v in node.values():
                yield from refs(v)
        elif isinstance(node, list):
            for v in node:
                yield from refs(v)

    for ref in refs(doc):
        assert ref.startswith("#/"), ref
        target = doc
        for part in ref[2:].split("/"):
            assert part in target, f"{ref} does not resolve"
            target = target[part]
    body = doc["paths"]["/localize"]["post"]["requestBody"]["content"]["application/json"]
    props = body["schema"]["properties"]
    assert props["sensor"]["properties"]["width"]["type"] == "integer"
    assert set(props["events"]["properties"]) == {"x", "y", "t", "p"}
    # every body type is in the document, the binary ones described
    from service.decode import CONTENT_TYPES

    content = doc["paths"]["/localize"]["post"]["requestBody"]["content"]
    assert set(content) == set(CONTENT_TYPES)
    for ct in CONTENT_TYPES[1:]:
        assert content[ct]["schema"]["format"] == "binary" and content[ct]["schema"]["description"]


def test_reloads_under_load_fail_no_request(
    make_app, window, index_dir, index_copy, mismatched_index
):
    """8 clients query without pause while the index is reloaded back and forth 6 times and
    once to a broken index (#15): every request answers 200, each from one whole index, and
    the broken reload is refused (409) with the last good index still serving."""
    app = make_app(workers=2, max_queue=32)
    dirs = [str(index_copy), str(index_dir)] * 3

    async def scenario():
        async with _async_client(app) as c:
            stop = asyncio.Event()
            seen: list[tuple[int, str]] = []

            async def client():
                while not stop.is_set():
                    r = await c.post("/localize", **octet(window))
                    seen.append((r.status_code, r.json().get("index", {}).get("dir", r.text)))

            tasks = [asyncio.create_task(client()) for _ in range(8)]
            await asyncio.sleep(0.2)
            for d in dirs:
                r = await c.post("/admin/reload", json={"index_dir": d})
                assert r.status_code == 200, r.text
                await asyncio.sleep(0.1)
            bad = await c.post("/admin/reload", json={"index_dir": str(mismatched_index)})
            assert bad.status_code == 409 and "does not match" in bad.json()["detail"]
            await asyncio.sleep(0.1)
            stop.set()
            await asyncio.gather(*tasks)
            return seen

    seen = asyncio.run(scenario())
    assert len(seen) >= 16
    assert [s for s, _ in seen if s != 200] == []
    assert {d for _, d in seen} <= {str(index_dir), str(index_copy)}
    assert seen[-1][1] == str(index_dir)  # the last good reload serves after the refused one


def test_an_index_update_under_load_fails_no_request(make_app, window, index_dir, tmp_path):
    """#14: 8 clients query an index while ``evpr index remove`` writes its next version in
    place and the service reloads it: every request answers 200, each from one whole version
    (old or new, by index id and count), and the new one serves after the reload."""
    from evpr.runtime.index_store import IndexStore
    from index_builder.update import remove

    live = tmp_path / "index"
    shutil.copytree(index_dir, live)
    first = IndexStore.load(live).metadata([0])[0]["id"]
    app = make_app(workers=2, max_queue=32)

    async def scenario():
        async with _async_client(app) as c:
            assert (await c.post("/admin/reload", json={"index_dir": str(live)})).status_code == 200
            old = (await c.get("/info")).json()["index"]
            stop = asyncio.Event()
            seen: list[tuple[int, str]] = []

            async def client():
                while not stop.is_set():
                    r = await c.post("/localize", **octet(window))
                    seen.append((r.status_code, r.json().get("index", {}).get("id")))

            tasks = [asyncio.create_task(client()) for _ in range(8)]
            await asyncio.sleep(0.2)
            await asyncio.to_thread(remove, live, [first, "no-such"], True)
            await asyncio.sleep(0.2)  # the old version keeps answering from its own files
            r = await c.post("/admin/reload", json={"index_dir": str(live)})
            assert r.status_code == 200, r.text
            await asyncio.sleep(0.2)
            stop.set()
            await asyncio.gather(*tasks)
            new = (await c.get("/info")).json()["index"]
            return old, new, seen

    old, new, seen = asyncio.run(scenario())
    assert new["count"] == old["count"] - 1 and new["id"] != old["id"]
    assert [s for s, _ in seen if s != 200] == []
    assert {i for _, i in seen} <= {old["id"], new["id"]}
    assert seen[-1][1] == new["id"]


def test_the_watch_swaps_in_a_new_index_version_by_itself(make_app, window, index_dir, tmp_path):
    """EVPR_WATCH_INDEX_S (#14): after ``evpr index remove`` rewrites INDEX_DIR, the service
    serves the new version within a few intervals, with no reload call, and keeps answering."""
    from evpr.runtime.index_store import IndexStore
    from index_builder.update import remove

    live = tmp_path / "index"
    shutil.copytree(index_dir, live)
    first = IndexStore.load(live).metadata([0])[0]["id"]
    with TestClient(make_app(watch_index_s=0.1)) as c:
        assert c.post("/admin/reload", json={"index_dir": str(live)}).status_code == 200
        old = c.get("/info").json()["index"]
        remove(live, [first])
        deadline = time.monotonic() + 20
        while c.get("/info").json()["index"]["id"] == old["id"]:
            assert c.post("/localize", **octet(window)).status_code == 200
            assert time.monotonic() < deadline, "the watch did not pick the new version up"
            time.sleep(0.05)
        new = c.get("/info").json()["index"]
        assert new["count"] == old["count"] - 1
        r = c.post("/localize", **octet(window, top_k=50))
        assert r.status_code == 200 and first not in {m["id"] for m in r.json()["matches"]}
        assert 'evpr_reloads_total{outcome="ok"} 2.0' in c.get("/metrics").text


def test_a_request_that_takes_too_long_is_a_503(make_app, window, monkeypatch):
    """EVPR_REQUEST_TIMEOUT_S bounds decoding + computing (#15): a 503 with Retry-After, the
    timeout counted; the service keeps answering."""
    real = localize_api.localize_with_shortlist
    slow = threading.Event()

    def held(*args, **kw):
        if not slow.is_set():
            slow.set()
            time.sleep(1.5)
        return real(*args, **kw)

    monkeypatch.setattr(localize_api, "localize_with_shortlist", held)
    with TestClient(make_app(request_timeout_s=0.3)) as c:
        t0 = time.perf_counter()
        r = c.post("/localize", **octet(window))
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        assert "EVPR_REQUEST_TIMEOUT_S" in r.json()["detail"]
        assert time.perf_counter() - t0 < 1.4  # answered at the limit, not when the work ended
        time.sleep(1.3)  # the abandoned computation finishes in its thread
        assert c.post("/localize", **octet(window)).status_code == 200
        assert "evpr_request_timeouts_total 1.0" in c.get("/metrics").text


def test_rerank_order_follows_the_edge_check(make_app, resources, window, monkeypatch):
    """With model.json's ``rerank_edge_weight`` (chosen on val) and an index with edge maps,
    re-ranked matches are in the order of ``logit - w * (distance + edge_weight * edge cost)``;
    each match's ``edge_cost`` is the check computed independently from the query's event frame
    and the index's edge map; EVPR_RERANK_EDGE_WEIGHT=0 turns it off."""
    from svc_helpers import reference_frame

    from evpr.core.scoring import fused_scores
    from evpr.events.edges import edge_costs, frame_edges

    assert resources.edges and resources.index.has_edges  # a fresh index has edge maps

    def matches(c):
        return c.post("/localize", **octet(window, rerank="true", top_k="5")).json()["matches"]

    monkeypatch.setitem(resources.models.meta, "rerank_distance_weight", 2.0)
    monkeypatch.setitem(resources.models.meta, "rerank_edge_weight", 0.5)
    cfg = resources.models.edge_config
    frame = reference_frame(resources, window)
    q = frame_edges(frame, cfg)
    retr, _ = resources.models.embed_event_frames(frame[None])
    _, found = resources.index.search(retr, min(50, len(resources.index)))
    meta = resources.index.metadata(found[0])
    row_of = {str(m["id"]): int(r) for r, m in zip(found[0], meta, strict=True)}
    with TestClient(make_app()) as c:
        defaults = c.get("/info").json()["defaults"]
        assert defaults["rerank_edge_weight"] == 0.5 and defaults["edge_check"] is True
        ms = matches(c)
        rows = [row_of[m["id"]] for m in ms]
        want = edge_costs(q, resources.index.edges(np.array(rows)), cfg)
        np.testing.assert_allclose([m["edge_cost"] for m in ms], want, rtol=1e-5, atol=1e-5)
        p = np.clip([m["rerank_score"] for m in ms], 1e-12, 1 - 1e-12)
        d = np.array([m["retrieval_distance"] for m in ms])
        f = fused_scores(np.log(p / (1 - p)), d, 2.0, want, 0.5)
        assert np.all(np.diff(f) <= 1e-5)  # best fused score first
    with TestClient(make_app(rerank_edge_weight=0.0)) as c:  # the operator's setting wins
        assert c.get("/info").json()["defaults"]["rerank_edge_weight"] == 0.0
        assert all(m["edge_cost"] is None for m in matches(c))
        plain = c.post("/localize", **octet(window, rerank="false")).json()["matches"]
        assert all(m["edge_cost"] is None for m in plain)


def test_an_index_without_edge_maps_serves_without_the_edge_check(
    models_dir, index_dir, window, tmp_path, caplog, monkeypatch
):
    """An index built before the edge maps loads and serves; the check is off (logged at
    start-up, ``defaults.edge_check`` false, no ``edge_cost``), whatever model.json asks."""
    from svc_helpers import edgeless_copy

    from service.resources import load_resources

    old = edgeless_copy(index_dir, tmp_path / "old")
    with caplog.at_level("WARNING", logger="service.resources"):
        res = load_resources(models_dir, old, ort_threads=1)
    monkeypatch.setitem(res.models.meta, "rerank_distance_weight", 2.0)
    monkeypatch.setitem(res.models.meta, "rerank_edge_weight", 0.5)
    assert not res.edges and not res.index.has_edges
    settings = Settings(models_dir=models_dir, index_dir=old, ort_threads=1, default_rerank=True)
    with TestClient(create_app(settings, resources=res)) as c:
        defaults = c.get("/info").json()["defaults"]
        assert defaults["edge_check"] is False and defaults["rerank_edge_weight"] == 0.0
        r = c.post("/localize", **octet(window, rerank="true", top_k="3"))
        assert r.status_code == 200, r.text
        assert all(
            m["edge_cost"] is None and m["rerank_score"] is not None for m in r.json()["matches"]
        )
    # model.json of the tiny run may not ask for the check; the log says why it is off when it does
    from service.resources import edge_check_usable

    with caplog.at_level("WARNING", logger="service.resources"):
        assert edge_check_usable(res.models, res.index) is False
    assert "no edge maps" in caplog.text
