"""``Localizer.track`` and ``evpr localize --every-ms``: a real recording streamed through the
service in one session, the track written as CSV and GeoJSON."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from evpr.cli import main as evpr_main
from evpr.client import Localizer, TrackPoint, write_csv, write_geojson
from evpr.client.track import window_ends
from evpr.core.errors import EvprError
from evpr.events.readers import read_events

URL = "http://testserver"
KEY = "k3y"
BAG = "ros1_event_packets_evt3_640x480.bag"  # 2.08 s of a real Prophesee sensor


def _check_track(csv_path, geo_path, n: int, sequence: int) -> None:
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == n and list(rows[0]) == list(TrackPoint.__dataclass_fields__)
    ts = [int(r["t_us"]) for r in rows]
    assert ts == sorted(ts) and len(set(ts)) == n
    lengths = [int(r["length"]) for r in rows]
    assert lengths == [min(i + 1, sequence) for i in range(n)]
    for r in rows:
        assert -90 <= float(r["lat"]) <= 90 and -180 <= float(r["lon"]) <= 180
        assert 0 <= float(r["confidence"]) <= 1 and r["top_id"]
        # a column per row: the calibrated probabilities and the fix decisions
        assert 0 <= float(r["p_correct"]) <= 1 and 0 <= float(r["single_p_correct"]) <= 1
        assert r["fix"] in ("True", "False") and r["single_fix"] in ("True", "False")
    geo = json.loads(geo_path.read_text())
    assert geo["type"] == "FeatureCollection"
    line, *points = geo["features"]
    assert line["geometry"]["type"] == "LineString" and len(line["geometry"]["coordinates"]) == n
    assert [p["geometry"]["type"] for p in points] == ["Point"] * n
    lon, lat = points[-1]["geometry"]["coordinates"]
    assert (lat, lon) == pytest.approx((float(rows[-1]["lat"]), float(rows[-1]["lon"])))
    assert points[0]["properties"]["t_us"] == ts[0]


def test_track_of_a_real_recording(app, real_events_dir, tmp_path):
    stream, _ = read_events(real_events_dir / BAG)
    with TestClient(app, base_url=URL) as tc, Localizer(URL, api_key=KEY, client=tc) as loc:
        points = loc.track(stream, every_ms=100, sequence=5, progress=False, top_k=3)
    ends = window_ends(stream, 100, 25)
    assert 15 <= len(points) <= len(ends)  # windows without events are skipped
    assert all(p.t_us in set(ends.tolist()) for p in points)
    _check_track(
        write_csv(points, tmp_path / "t.csv"),
        write_geojson(points, tmp_path / "t.geojson"),
        len(points),
        5,
    )


def test_localize_cli_streams_a_track(client_artifacts, real_events_dir, tmp_path, capsys):
    from service.runner import start_server

    _, models, index = client_artifacts
    with start_server(index, models, env={"EVPR_ORT_THREADS": "1"}) as server:
        out = tmp_path / "run" / "track"
        argv = ["localize", str(real_events_dir / BAG), "--url", server.url]
        argv += ["--every-ms", "200", "--sequence", "3", "--out", str(out)]
        assert evpr_main(argv) == 0
    printed = capsys.readouterr().out
    assert "estimates every 200 ms" in printed and "of them fixes" in printed
    csv_path, geo_path = out.with_name("track.csv"), out.with_name("track.geojson")
    with csv_path.open() as f:
        n = sum(1 for _ in f) - 1
    assert n >= 8
    _check_track(csv_path, geo_path, n, 3)


def test_window_ends_and_bad_arguments():
    from evpr.events.types import EventStream, make_events

    t = np.arange(0, 1_000_001, 1000, dtype=np.int64)
    z = np.zeros(len(t), np.uint16)
    s = EventStream(make_events(z, z, t, np.ones(len(t), np.uint8)), 10, 10)
    ends = window_ends(s, 100, 25)
    assert ends[0] == 25_000 and ends[-1] <= 1_000_000 and np.all(np.diff(ends) == 100_000)
    with pytest.raises(EvprError, match="every_ms"):
        window_ends(s, 0, 25)
