"""The viewer's HTTP side: pages, thumbnails (and their refusal of anything not in the index),
map points, uploaded recordings, dataset samples and the results file."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from evpr.events.types import EVENT_DTYPE

SPARKLERS = "evt2_sparklers_gen3_640x480.raw"


@pytest.fixture
def viewer(make_app, artifacts, tmp_path):
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"format": "evpr-evaluation/1", "methods": {}}))
    app = make_app(dataset_dir=artifacts[0], results_file=results, max_upload_bytes=4 << 20)
    with TestClient(app) as c:
        yield c


def test_pages_and_static_files(viewer) -> None:
    r = viewer.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/ui"
    for path, kind, needle in [
        ("/ui", "text/html", "viewer.js"),
        ("/ui/results", "text/html", "results.js"),
        ("/ui/static/viewer.js", "javascript", "localize"),
        ("/ui/static/viewer.css", "text/css", "#matches"),
    ]:
        r = viewer.get(path)
        assert r.status_code == 200 and kind in r.headers["content-type"] and needle in r.text
    assert viewer.get("/ui/static/../app.py").status_code == 404
    assert viewer.get("/results.json").json()["format"] == "evpr-evaluation/1"
    info = viewer.get("/info").json()["viewer"]
    assert info["dataset"] and info["results"]


def test_thumbnails_of_listed_images(viewer, resources) -> None:
    meta = resources.index.metadata([0])[0]
    r = viewer.get(f"/images/{meta['id']}", params={"size": 64})
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    full = cv2.imread(meta["path"])
    assert max(img.shape[:2]) == min(64, max(full.shape[:2]))
    assert "max-age" in r.headers["cache-control"] and r.headers["etag"]
    again = viewer.get(
        f"/images/{meta['id']}", params={"size": 64}, headers={"If-None-Match": r.headers["etag"]}
    )
    assert again.status_code == 304 and not again.content
    assert (
        viewer.get(f"/images/{meta['id']}", params={"size": 65}).headers["etag"]
        != r.headers["etag"]
    )
    assert viewer.get(f"/images/{meta['id']}", params={"size": 8}).status_code == 422


@pytest.mark.parametrize(
    "path",
    [
        "/images/..%2F..%2Fetc%2Fpasswd",
        "/images/../../etc/passwd",
        "/images/%2Fetc%2Fpasswd",
        "/images//etc/passwd",
        "/images/daytime%2F..%2F..%2Fmodel.json",
        "/images/not-an-image-of-the-index",
    ],
)
def test_image_endpoint_refuses_what_the_index_does_not_list(viewer, path) -> None:
    r = viewer.get(path)
    assert 400 <= r.status_code < 500, (path, r.status_code)
    assert r.headers["content-type"] != "image/jpeg"


def test_image_endpoint_behind_the_api_key(make_app, resources) -> None:
    meta = resources.index.metadata([0])[0]
    with TestClient(make_app(api_key="k")) as c:
        assert c.get(f"/images/{meta['id']}").status_code == 401
        assert c.get("/map/points").status_code == 401
        ok = c.get(f"/images/{meta['id']}", headers={"Authorization": "Bearer k"})
        assert ok.status_code == 200 and ok.headers["cache-control"].startswith("private")
        assert c.get("/ui").status_code == 200  # the page itself is open; it asks for the key


def test_map_points(viewer, resources) -> None:
    pts = viewer.get("/map/points").json()
    assert pts["count"] == len(resources.index) == len(pts["lat"])
    np.testing.assert_allclose(pts["lat"], resources.index.locations()[:, 0], atol=1e-6)
    few = viewer.get("/map/points", params={"limit": 3}).json()
    assert len(few["lat"]) == 3 and few["rows"][0] == 0 and few["rows"][-1] == pts["count"] - 1


def test_upload_a_real_recording_and_localize_a_window(viewer, real_events_dir: Path) -> None:
    data = (real_events_dir / SPARKLERS).read_bytes()
    r = viewer.post("/recordings", params={"name": SPARKLERS}, content=data)
    assert r.status_code == 200, r.text
    rec = r.json()
    # the figures of shared/real-events/README.md
    assert (rec["width"], rec["height"], rec["events"]) == (640, 480, 521_252)
    assert (rec["t_first_us"], rec["t_last_us"]) == (913_716_224, 913_812_095)
    assert viewer.get(f"/recordings/{rec['id']}").json() == rec
    w = viewer.get(f"/recordings/{rec['id']}/window", params={"window_ms": 10})
    assert w.status_code == 200 and w.headers["content-type"] == "application/octet-stream"
    ev = np.frombuffer(w.content, EVENT_DTYPE)
    assert len(ev) == int(w.headers["x-evpr-events"]) > 0
    assert int(w.headers["x-evpr-t-end-us"]) == 913_812_095
    assert ev["t"].min() > 913_812_095 - 10_000 and ev["t"].max() == 913_812_095
    out = viewer.post(
        "/localize",
        params={"width": 640, "height": 480, "return_frame": "true", "top_k": 3},
        content=w.content,
        headers={"content-type": "application/octet-stream"},
    )
    assert out.status_code == 200, out.text
    assert len(out.json()["matches"]) == 3 and out.json()["frame_png_base64"]


def test_bad_uploads_are_4xx(viewer) -> None:
    assert viewer.post("/recordings", params={"name": "x.raw"}, content=b"").status_code == 422
    r = viewer.post("/recordings", params={"name": "x.bin"}, content=b"\x00garbage" * 100)
    assert r.status_code == 422 and "x.bin" in r.json()["detail"]
    big = viewer.post("/recordings", params={"name": "x.raw"}, content=b"0" * (5 << 20))
    assert big.status_code == 413
    assert viewer.post("/recordings", content=b"abc").status_code == 422  # no name
    bad = viewer.post("/recordings", params={"name": "a.raw", "sensor": "big"}, content=b"x")
    assert bad.status_code == 422 and "WIDTHxHEIGHT" in bad.json()["detail"]
    assert viewer.get("/recordings/nope/window").status_code == 404


def test_dataset_samples(viewer, artifacts) -> None:
    data = viewer.get("/samples").json()
    assert data["split"] == "test" and data["samples"]
    s = data["samples"][0]
    w = viewer.get(f"/samples/{s['traverse']}/{s['index']}/window")
    assert w.status_code == 200
    assert float(w.headers["x-evpr-lat"]) == pytest.approx(s["lat"])
    assert int(w.headers["x-evpr-t-end-us"]) == s["t_us"]
    assert len(w.content) == 13 * int(w.headers["x-evpr-events"])
    assert viewer.get(f"/samples/{s['traverse']}/99999/window").status_code == 404
    assert viewer.get("/samples/nope/0/window").status_code == 404
    assert (
        viewer.get(f"/samples/{s['traverse']}/0/window", params={"window_ms": 0}).status_code == 422
    )


def test_without_dataset_or_results(client) -> None:
    assert client.get("/samples").status_code == 404
    assert "--results" in client.get("/results.json").json()["detail"]
    assert client.get("/info").json()["viewer"] == {"dataset": None, "results": None}
