"""Sequence sessions: the bounded store, the API's session block, resets, errors, concurrency,
the temporal-window ensemble and the session metrics."""

from __future__ import annotations

import asyncio

import httpx
import pytest
from fastapi.testclient import TestClient
from svc_helpers import FakeClock, json_body, octet, tiny_observation

from service.sessions import SessionStore


def test_store_bounds_lru_and_ttl():
    clock = FakeClock()
    store = SessionStore(max_sessions=2, history=3, ttl_s=10.0, clock=clock)
    a, new = store.acquire("a")
    assert new and len(store) == 1
    for t in range(5):
        a.history.append(tiny_observation(float(t)))
    assert [o.t_s for o in a.history] == [2.0, 3.0, 4.0]  # history bounded, oldest dropped
    assert a.nbytes() == 3 * tiny_observation(0).nbytes
    clock.t += 1
    store.acquire("b")
    clock.t += 1
    assert store.acquire("a") == (a, False)  # a is now the most recently used
    store.acquire("c")  # full: the least recently used (b) is evicted
    assert store.get("b") is None and store.get("a") is a and store.evicted == 1
    clock.t += 10.5  # a and c idle beyond the TTL
    assert len(store) == 0 and store.expired == 2
    again, new = store.acquire("a")
    assert new and again is not a and len(again.history) == 0
    assert store.reset("a") and not store.reset("a")
    with pytest.raises(ValueError, match="bad session id"):
        store.acquire("../etc")


def _seq_requests(client, windows, session, n=4, **params):
    out = []
    for s, w in windows[:n]:
        r = client.post("/localize", **octet(w, t_end_us=s.t_us, session=session, **params))
        assert r.status_code == 200, r.text
        out.append(r.json())
    return out


def test_session_answers_grow_and_reset(make_app, windows):
    with TestClient(make_app(default_rerank=False)) as c:
        answers = _seq_requests(c, windows, "robot-1", top_k=3)
        seqs = [a["sequence"] for a in answers]
        assert [q["length"] for q in seqs] == [1, 2, 3, 4]
        assert [q["new"] for q in seqs] == [True, False, False, False]
        assert {q["method"] for q in seqs} == {"seqslam"}  # a dataset index has a route order
        for a in answers:
            q = a["sequence"]
            assert len(q["matches"]) == 3 and q["matches"][0]["rank"] == 1
            probs = [m["probability"] for m in q["matches"]]
            assert probs == sorted(probs, reverse=True) and 0 <= q["location"]["confidence"] <= 1
            assert a["timings_ms"]["sequence"] >= 0
            assert a["matches"]  # the single-burst answer is still there
        # the first answer rests on one query: its sequence order is the retrieval order
        assert [m["id"] for m in seqs[0]["matches"]] == [m["id"] for m in answers[0]["matches"]]
        info = c.get("/sessions/robot-1").json()
        assert info["queries"] == 4 and info["history"] == 4 and info["history_bytes"] > 0
        # the trail the viewer follows: each query's sequence estimate, oldest first
        assert [(p["lat"], p["lon"]) for p in info["trail"]] == [
            (q["location"]["lat"], q["location"]["lon"]) for q in seqs
        ]
        ends = [p["t_end_us"] for p in info["trail"]]
        assert ends == sorted(ends) and ends[-1] == info["last_t_us"]
        listing = c.get("/sessions").json()
        assert listing["count"] == 1 and listing["sessions"][0]["id"] == "robot-1"
        # sequence=2 uses the last two only
        s, w = windows[4]
        r = c.post("/localize", **octet(w, t_end_us=s.t_us, session="robot-1", sequence=2))
        assert r.json()["sequence"]["length"] == 2 and r.json()["sequence"]["queries"] == 5
        assert c.delete("/sessions/robot-1").json() == {"reset": True, "session": "robot-1"}
        assert c.get("/sessions/robot-1").status_code == 404
        assert c.delete("/sessions/robot-1").status_code == 404
        again = _seq_requests(c, windows, "robot-1", n=1)[0]["sequence"]
        assert again["new"] and again["length"] == 1
        text = c.get("/metrics").text
        assert "evpr_sessions 1.0" in text
        assert 'evpr_session_events_total{event="created"} 2.0' in text


def test_a_restart_starts_every_session_afresh(make_app, windows):
    with TestClient(make_app()) as c:
        _seq_requests(c, windows, "r", n=3)
    with TestClient(make_app()) as c:  # a new process: state is in memory only
        assert c.get("/sessions/r").status_code == 404
        seq = _seq_requests(c, windows, "r", n=1)[0]["sequence"]
        assert seq["new"] and seq["length"] == 1


def test_hmm_on_request_and_json_bodies(make_app, windows):
    with TestClient(make_app()) as c:
        for s, w in windows[:3]:
            body = json_body(w, t_end_us=s.t_us, session="j", sequence_method="hmm")
            r = c.post("/localize", json=body)
            assert r.status_code == 200, r.text
        assert r.json()["sequence"]["method"] == "hmm" and r.json()["sequence"]["length"] == 3


def _shortlist_orders(res, stream, t_end_us: int, depth: int, weight: float):
    """In-process: the shortlist's ids in retrieval order, and ordered by the fused cost
    ``distance - logit / weight``."""
    import numpy as np
    from svc_helpers import reference_frame

    retr, cls = res.models.embed_event_frames(reference_frame(res, stream, t_end_us)[None])
    dist, ids = res.index.search(retr, min(depth, len(res.index)))
    dist, ids = dist[0].astype(np.float64), ids[0]
    logits = res.models.rerank(cls[0], res.index.cls_features(ids)).astype(np.float64)
    fused = ids[np.argsort(dist - logits / weight, kind="stable")]
    return [[str(m["id"]) for m in res.index.metadata(v)] for v in (ids, fused)]


@pytest.mark.parametrize("sequence_rerank", [True, False])
def test_session_costs_fuse_the_reranker(make_app, windows, resources, sequence_rerank):
    """A re-ranked session request matches on ``distance - logit / w`` over its whole
    shortlist (EVPR_SEQUENCE_RERANK); without it, or without re-ranking, on the distances.
    The single-burst matches are the same either way."""
    weight = 1.0  # small: the logits weigh a lot, so the two orders differ somewhere
    app = make_app(  # depth 5 < the 12 of the shortlist: the fused costs score all 12
        rerank_distance_weight=weight,
        sequence_rerank=sequence_rerank,
        sequence_depth=12,
        default_rerank_depth=5,
    )
    moved = 0
    with TestClient(app) as c:
        for n, (s, w) in enumerate(windows[:4]):
            q = dict(t_end_us=s.t_us, top_k=3)
            a = c.post("/localize", **octet(w, session=f"f{n}", **q)).json()
            plain = c.post("/localize", **octet(w, **q)).json()
            off = c.post("/localize", **octet(w, session=f"g{n}", rerank="false", **q)).json()
            seq = a["sequence"]
            assert seq["costs"] == ("fused" if sequence_rerank else "distance")
            assert off["sequence"]["costs"] == "distance"  # not re-ranked: the distances
            assert [m["id"] for m in a["matches"]] == [m["id"] for m in plain["matches"]]
            retrieval, fused = _shortlist_orders(resources, w, s.t_us, 12, weight)
            # one query in the session: its order is its own costs' order
            assert seq["matches"][0]["id"] == (fused if sequence_rerank else retrieval)[0]
            assert off["sequence"]["matches"][0]["id"] == retrieval[0]
            moved += retrieval[0] != fused[0]
    assert moved, "the logits never moved the top candidate: the two costs look alike here"


@pytest.mark.parametrize(
    ("params", "status", "needle"),
    [
        ({"session": "has space"}, 422, "session"),
        ({"session": "x" * 65}, 422, "session"),
        ({"sequence": 3}, 422, "need a session"),
        ({"sequence_method": "hmm"}, 422, "need a session"),
        ({"session": "a", "sequence": 0}, 422, "sequence"),
        ({"session": "a", "sequence": 21}, 422, "EVPR_SESSION_HISTORY"),
        ({"session": "a", "sequence_method": "viterbi"}, 422, "sequence_method"),
        ({"windows_ms": "10,abc"}, 422, "windows_ms"),
        ({"windows_ms": ",".join(["5"] * 9)}, 422, "windows_ms"),
        ({"windows_ms": "0,25"}, 422, "windows_ms"),
    ],
)
def test_bad_session_options_are_4xx(client, window, params, status, needle):
    r = client.post("/localize", **octet(window, **params))
    assert r.status_code == status, r.text
    assert needle in r.json()["detail"]


def test_bad_session_ids_in_paths_are_422(client):
    assert client.get("/sessions/bad%20id").status_code == 422
    assert client.delete("/sessions/" + "x" * 65).status_code == 422


def test_a_query_older_than_the_session_is_409(client, windows):
    (s1, w1), (s2, w2) = windows[0], windows[1]
    assert client.post("/localize", **octet(w2, t_end_us=s2.t_us, session="o")).status_code == 200
    r = client.post("/localize", **octet(w1, t_end_us=s1.t_us, session="o"))
    assert r.status_code == 409 and "time order" in r.json()["detail"]
    assert client.get("/sessions/o").json()["queries"] == 1  # the refused query left no trace


def test_concurrent_requests_to_one_session_are_serialised(make_app, window):
    app = make_app(workers=4, max_queue=16)
    t_end = int(window.t_last_us)

    async def scenario():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://svc") as c:
            rs = await asyncio.gather(
                *[
                    c.post("/localize", **octet(window, t_end_us=t_end, session="c"))
                    for _ in range(12)
                ]
            )
            assert all(r.status_code == 200 for r in rs), [r.text for r in rs]
            queries = sorted(r.json()["sequence"]["queries"] for r in rs)
            assert queries == list(range(1, 13))  # each request saw its own, whole state
            info = (await c.get("/sessions/c")).json()
            assert info["queries"] == 12 and info["history"] == 12

    asyncio.run(scenario())


def test_window_ensemble_fuses_distances(client, window, resources):
    t_end = int(window.t_last_us)
    one = client.post("/localize", **octet(window, t_end_us=t_end, rerank="false", top_k=40))
    ens = client.post(
        "/localize",
        **octet(window, t_end_us=t_end, rerank="false", top_k=40, windows_ms="10,25"),
    )
    assert one.status_code == ens.status_code == 200, ens.text
    a, b = one.json(), ens.json()
    assert b["window"]["lengths_ms"] == [10.0, 25.0] and a["window"]["lengths_ms"] == [25.0]
    assert b["window"]["t_end_us"] == t_end and b["window"]["t_start_us"] == t_end - 25_000
    # the fused distance of an image is the mean of its distances to the two windows' queries
    short = client.post(
        "/localize",
        **octet(window, t_end_us=t_end, rerank="false", top_k=40, window_ms=10),
    ).json()
    d25 = {m["id"]: m["retrieval_distance"] for m in a["matches"]}
    d10 = {m["id"]: m["retrieval_distance"] for m in short["matches"]}
    for m in b["matches"]:
        assert m["retrieval_distance"] == pytest.approx((d10[m["id"]] + d25[m["id"]]) / 2, abs=2e-3)
    dists = [m["retrieval_distance"] for m in b["matches"]]
    assert dists == sorted(dists)
