"""POST /localize with every content type, options, sensor mapping and the returned frame."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest
from svc_helpers import (
    KINDS,
    encode,
    json_body,
    octet,
    reference_frame,
    reference_ranking,
    served_depth,
    served_distance_weight,
    served_edge_weight,
)

from evpr.core.scoring import fused_scores
from evpr.events.geometry import map_to_grid
from evpr.events.types import EventStream


@pytest.fixture(scope="module")
def reference(resources, window):
    return reference_ranking(resources, window, top_k=10, depth=served_depth(resources))


@pytest.mark.parametrize("kind", KINDS)
def test_every_content_type_gives_the_in_process_ranking(
    client, window, reference, resources, kind
):
    r = client.post("/localize", **encode(window, kind))
    assert r.status_code == 200, r.text
    out = r.json()
    ids, scores = reference
    assert [m["id"] for m in out["matches"]] == ids
    np.testing.assert_allclose([m["rerank_score"] for m in out["matches"]], scores, atol=1e-5)
    assert [m["rank"] for m in out["matches"]] == list(range(1, len(ids) + 1))
    assert out["window"]["events"] == len(window)
    assert out["window"]["events_received"] == len(window)
    assert out["window"]["t_end_us"] - out["window"]["t_start_us"] == 25_000
    for stage in ("queue", "decode", "frame", "embed", "search", "rerank", "total"):
        assert out["timings_ms"][stage] >= 0
    assert out["timings_ms"]["total"] >= out["timings_ms"]["embed"]
    assert out["model"]["files"] == resources.models.identity["files"]
    assert out["index"]["count"] == len(resources.index)


def test_matches_carry_the_index_metadata(client, window, resources):
    out = client.post("/localize", **octet(window, top_k=3)).json()
    assert len(out["matches"]) == 3
    rows = {str(m["id"]): m for m in resources.index.metadata(np.arange(len(resources.index)))}
    for m in out["matches"]:
        assert m["lat"] == pytest.approx(rows[m["id"]]["lat"])
        assert m["lon"] == pytest.approx(rows[m["id"]]["lon"])
        assert m["retrieval_distance"] >= 0
        assert 0.0 <= m["rerank_score"] <= 1.0
    # best first by the served order: logit - w * (distance + edge weight * edge cost)
    w, e = served_distance_weight(resources), served_edge_weight(resources)
    p = np.clip([m["rerank_score"] for m in out["matches"]], 1e-12, 1 - 1e-12)
    edge = [m["edge_cost"] for m in out["matches"]]
    assert all((c is not None) == bool(w and e) for c in edge)
    d = [m["retrieval_distance"] for m in out["matches"]]
    fused = fused_scores(np.log(p / (1 - p)), d, w, None if edge[0] is None else edge, e)
    assert np.all(np.diff(fused) <= 1e-5)
    loc = out["location"]
    assert 0.0 <= loc["confidence"] <= 1.0 and 1 <= loc["support"] <= 3


def test_no_rerank_is_the_retrieval_order(client, window, resources):
    out = client.post("/localize", **octet(window, top_k=5, rerank="false")).json()
    ids, dist = reference_ranking(resources, window, top_k=5, depth=5, rerank=False)
    assert [m["id"] for m in out["matches"]] == ids
    got = [m["retrieval_distance"] for m in out["matches"]]
    np.testing.assert_allclose(got, dist, rtol=1e-5, atol=1e-6)
    assert got == sorted(got)
    assert all(m["rerank_score"] is None for m in out["matches"])


def test_json_options_and_query_options(client, window):
    body = json_body(window, top_k=2, rerank=False)
    out = client.post("/localize", json=body).json()
    assert len(out["matches"]) == 2 and out["matches"][0]["rerank_score"] is None
    # a query parameter the body does not set still applies; the body wins where both do
    out = client.post("/localize", json=json_body(window), params={"top_k": 4}).json()
    assert len(out["matches"]) == 4
    out = client.post("/localize", json=json_body(window, top_k=1), params={"top_k": 4}).json()
    assert len(out["matches"]) == 1
    # a JSON null is "not set": the query parameter (else the service's default) applies
    body = json_body(window, rerank=None)
    out = client.post("/localize", json=body, params={"rerank": "false"}).json()
    assert out["matches"][0]["rerank_score"] is None
    assert client.post("/localize", json=body).json()["matches"][0]["rerank_score"] is not None


def test_window_options_pick_the_window(client, window, resources):
    t = window.events["t"]
    t_end = int(t[len(t) // 2])
    out = client.post("/localize", **octet(window, t_end_us=t_end, window_ms=5)).json()
    inside = int(((t > t_end - 5000) & (t <= t_end)).sum())
    assert out["window"] == {
        "t_start_us": t_end - 5000,
        "t_end_us": t_end,
        "events": inside,
        "events_received": len(window),
        "lengths_ms": [5.0],
    }


def test_return_frame_is_the_event_frame_as_png(client, window, resources):
    out = client.post("/localize", **octet(window, return_frame="true")).json()
    png = base64.b64decode(out["frame_png_base64"])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    fw, fh = resources.frame_grid
    assert img.shape == (fh, fw) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, reference_frame(resources, window))
    assert client.post("/localize", **octet(window)).json()["frame_png_base64"] is None


def test_a_sensor_twice_as_large_maps_onto_the_model_grid(client, window):
    ev = window.events.copy()
    ev["x"] *= 2
    ev["y"] *= 2  # (2x + 0.5) / 2 floors back to x: the same frame, the same answer
    big = EventStream(ev, window.width * 2, window.height * 2)
    a = client.post("/localize", **octet(window, return_frame="true")).json()
    b = client.post("/localize", **octet(big, return_frame="true")).json()
    assert [m["id"] for m in b["matches"]] == [m["id"] for m in a["matches"]]
    assert b["frame_png_base64"] == a["frame_png_base64"]


def test_a_sensor_of_another_aspect_is_cropped_onto_the_grid(client, window, resources):
    rng = np.random.default_rng(1)
    w, h = 640, 360  # 16:9 onto the 4:3 grid: the sides are cut
    ev = window.events.copy()
    ev["x"] = rng.integers(0, w, len(ev))
    ev["y"] = rng.integers(0, h, len(ev))
    other = EventStream(ev, w, h)
    out = client.post("/localize", **octet(other, return_frame="true")).json()
    fw, fh = resources.frame_grid
    assert out["window"]["events"] == len(map_to_grid(ev, w, h, fw, fh)) < len(ev)
    png = base64.b64decode(out["frame_png_base64"])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, reference_frame(resources, other))


def test_a_real_raw_file_without_a_geometry_line(client, real_events_dir):
    """The Gen3 sample as one EVT 2.0 body, no query geometry: its header names a 640x480
    sensor (``% plugin_name hal_plugin_gen3_fx3``), mapped onto the model's grid (#15)."""
    body = (real_events_dir / "evt2_sparklers_gen3_640x480.raw").read_bytes()
    r = client.post("/localize", content=body, headers={"content-type": "application/x-evt2"})
    assert r.status_code == 200, r.text
    assert r.json()["window"]["events_received"] == 521_252
