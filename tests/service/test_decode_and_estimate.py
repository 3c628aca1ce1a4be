"""Units without models: body decoding details and the location estimate."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.confidence import estimate_location
from evpr.core.geo import MATCH_RADIUS_M as RADIUS_M
from evpr.core.geo import distance_m
from evpr.events.readers import encode_evt3, parse_raw_header
from evpr.events.readers.raw_header import header_geometry
from evpr.events.types import EVENT_DTYPE, make_events
from service.decode import DecodeError, decode_body, decode_raw, media_type


def _events(n=50, w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    return make_events(
        rng.integers(0, w, n),
        rng.integers(0, h, n),
        np.sort(rng.integers(0, 10_000, n)),
        rng.integers(0, 2, n),
    )


@pytest.mark.parametrize(
    "header, geometry",
    [
        (b"% evt 3.0\n% geometry 640x480\n", (640, 480)),
        (b"% format EVT3;width=1280;height=720\n", (1280, 720)),
        (b"% Width 320\n% Height 240\n", (320, 240)),
        (b"% evt 3.0\n% width abc\n% height 10\n", None),
        (b"% evt 3.0\n", None),
        (b"", None),
    ],
)
def test_header_geometry_reads_the_parsed_header(header, geometry):
    parsed, _ = parse_raw_header(header + b"% end\n" if header else b"")
    assert header_geometry(parsed) == geometry


def test_raw_geometry_from_the_header_or_the_query():
    ev = _events()
    chunk = encode_evt3(ev, 64, 48)
    got = decode_raw(chunk, "evt3", None, None)
    assert (got.width, got.height) == (64, 48)
    np.testing.assert_array_equal(got.events, ev)
    bare = encode_evt3(ev, 64, 48, header=False)
    got = decode_raw(bare, "evt3", 64, 48)
    np.testing.assert_array_equal(got.events[["x", "y", "p"]], ev[["x", "y", "p"]])
    # no geometry anywhere: the events' bounds (64x48 here), rounded up to a Prophesee sensor
    got = decode_raw(bare, "evt3", None, None)
    assert (got.width, got.height) == (304, 240)  # Gen1 ATIS, the smallest
    # a header naming its sensor but no geometry line (older Metavision)
    named = b"% evt 3.0\n% plugin_name hal_plugin_gen41_evk3\n% system_ID 48\n% end\n" + bare
    got = decode_raw(named, "evt3", None, None)
    assert (got.width, got.height) == (1280, 720)
    assert (decode_raw(named, "evt3", 64, 48).width, got.height) == (64, 720)  # the query wins
    with pytest.raises(DecodeError) as err:
        decode_raw(bare, "evt3", 64, None)
    assert err.value.status == 422 and "both" in err.value.detail


def test_packed_records_are_13_bytes_little_endian():
    ev = _events(3)
    body = b"".join(
        int(e["x"]).to_bytes(2, "little")
        + int(e["y"]).to_bytes(2, "little")
        + int(e["t"]).to_bytes(8, "little", signed=True)
        + int(e["p"]).to_bytes(1, "little")
        for e in ev
    )
    assert EVENT_DTYPE.itemsize == 13 and len(body) == 39
    stream, opts = decode_body("application/octet-stream", body, 64, 48)
    np.testing.assert_array_equal(stream.events, ev)
    assert opts == {}


def test_media_type_and_dispatch():
    assert media_type("Application/JSON; charset=utf-8") == "application/json"
    with pytest.raises(DecodeError) as err:
        decode_body("image/png", b"x", 1, 1)
    assert err.value.status == 415


def test_estimate_pools_the_matches_near_the_best():
    lat0, lon0 = -27.47, 153.02
    d = 1e-4  # ~11 m of latitude
    lat = np.array([lat0, lat0 + d, lat0 + 1e-2, lat0 - d])
    lon = np.full(4, lon0)
    w = np.array([0.9, 0.6, 0.8, 0.3])
    est = estimate_location(lat, lon, w, evidence=0.9)
    near = np.array([True, True, False, True])
    assert est["support"] == 3
    assert est["lat"] == pytest.approx(np.average(lat[near], weights=w[near]))
    assert est["confidence"] == pytest.approx(round(w[near].sum() / w.sum() * 0.9, 4))
    assert distance_m(lat0, lon0, est["lat"], est["lon"]) <= RADIUS_M
    # all matches far apart and no weight: the best match itself, zero confidence
    est = estimate_location(lat0 + np.arange(3) * 1e-2, np.full(3, lon0), np.zeros(3))
    assert (est["lat"], est["support"], est["confidence"]) == (lat0, 1, 0.0)


def test_haversine_metres():
    # one degree of latitude is ~111.2 km
    assert distance_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(111_195, rel=1e-3)


def test_a_sequence_belief_is_pooled_near_the_most_probable_place():
    """service.tracking pools the sequence's belief with estimate_location (candidates by
    belief, evidence 1): the confidence is the belief within 35 m of the most probable."""
    step = 10.0 / 111_195.0  # 10 m of latitude
    lat = np.array([-27.47 + 10 * step, -27.47 + 11 * step, -27.47 + 40 * step])
    loc = estimate_location(lat, np.full(3, 153.02), np.array([0.5, 0.3, 0.2]), evidence=1.0)
    assert loc["confidence"] == pytest.approx(0.8)
    assert lat[0] < loc["lat"] < lat[1]
