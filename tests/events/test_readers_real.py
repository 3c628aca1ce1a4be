"""The real recordings of ../shared/real-events: their README's figures, exactly, and
cross-checks against faery's decoders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evpr.cli import main as cli_main
from evpr.events.readers import iter_window_bounds, open_events, read_events

# file, --sensor, format, events, t_first_us, t_last_us, ON count, width, height (README.md)
REAL = [
    ("evt2_sparklers_gen3_640x480.raw", None, "evt2",
     521_252, 913_716_224, 913_812_095, 185_861, 640, 480),
    ("ros1_event_packets_evt3_640x480.bag", None, "rosbag1-evt3",
     343_474, 7_139_845, 9_218_023, 125_183, 640, 480),
    ("dvxplorer_320x240.aedat4", None, "aedat4",
     111_954, 1_605_537_493_718_345, 1_605_537_494_308_262, 55_023, 320, 240),
    ("rpg_shapes_rotation_davis240c.txt", None, "text",
     20_000, 2_097_134, 2_195_729, 8_560, 240, 180),
]  # fmt: skip
IDS = [r[2] for r in REAL]


@pytest.mark.parametrize(
    ("fname", "sensor", "fmt", "n", "t_first", "t_last", "on", "w", "h"), REAL, ids=IDS
)
def test_real_figures(real_events_dir, fname, sensor, fmt, n, t_first, t_last, on, w, h):
    stream, got_fmt = read_events(real_events_dir / fname, sensor=sensor)
    assert got_fmt == fmt
    assert (len(stream), stream.t_first_us, stream.t_last_us) == (n, t_first, t_last)
    assert int(stream.events["p"].sum()) == on
    assert (stream.width, stream.height) == (w, h)


@pytest.mark.parametrize(
    ("fname", "sensor", "fmt", "n", "t_first", "t_last", "on", "w", "h"), REAL, ids=IDS
)
def test_real_cli_info(real_events_dir, capsys, fname, sensor, fmt, n, t_first, t_last, on, w, h):
    argv = ["events", "info", str(real_events_dir / fname)] + (
        ["--sensor", sensor] if sensor else []
    )
    assert cli_main(argv) == 0
    assert json.loads(capsys.readouterr().out) == {
        "format": fmt, "events": n, "t_first_us": t_first, "t_last_us": t_last,
        "width": w, "height": h, "on": on,
    }  # fmt: skip


def test_real_raw_geometry_from_its_plugin_name(real_events_dir, capsys):
    """The Gen3 sample's header has no geometry line, only ``% plugin_name hal_plugin_gen3_fx3``
    and ``% system_ID 21``: they name a 640x480 sensor, with no flags."""
    path = real_events_dir / "evt2_sparklers_gen3_640x480.raw"
    src = open_events(path)
    assert (src.width, src.height) == (640, 480)
    assert src.extra["geometry_from"] == "% plugin_name hal_plugin_gen3_fx3"
    assert cli_main(["events", "info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["width"], info["height"], info["events"]) == (640, 480, 521_252)


def test_real_bag_triggers_are_not_cd_events(real_events_dir):
    src = open_events(real_events_dir / "ros1_event_packets_evt3_640x480.bag")
    assert sum(len(c) for c in src.chunks) == 343_474
    tr = src.extra["triggers"]
    # 4,157 EXT_TRIGGER edges on channel 6: 2,079 rising and 2,078 falling, i.e. the README's
    # 2,078 trigger (pulses), none of them counted among the CD events
    assert len(tr) == 4_157 and set(tr["id"].tolist()) == {6}
    assert int((tr["value"] == 0).sum()) == 2_078
    assert src.extra["topic"] == "/event_camera/events"


@pytest.mark.parametrize(
    ("fname", "sensor"),
    [("ros1_event_packets_evt3_640x480.bag", None), ("evt2_sparklers_gen3_640x480.raw", "640x480")],
)
def test_real_windows_match_whole(real_events_dir, monkeypatch, fname, sensor):
    from evpr.events.readers import prophesee_raw, rosbag1

    # odd chunk sizes: decoder state (time, wraps, half words) must survive every cut
    monkeypatch.setattr(rosbag1, "PACKET_BATCH_BYTES", 3001)
    monkeypatch.setattr(prophesee_raw, "CHUNK_BYTES", 65_537)
    path = real_events_dir / fname
    whole, _ = read_events(path, sensor=sensor)
    wins = list(iter_window_bounds(path, 25_000, sensor=sensor))
    got = np.concatenate([s.events for *_, s in wins])
    np.testing.assert_array_equal(got, whole.events)
    t = whole.events["t"]
    for a, b, s in wins[:: max(1, len(wins) // 7)]:
        assert b - a == 25_000
        assert len(s) == np.searchsorted(t, b) - np.searchsorted(t, a)


def test_real_text_against_loadtxt(real_events_dir):
    path = real_events_dir / "rpg_shapes_rotation_davis240c.txt"
    ref = np.loadtxt(path)
    stream, _ = read_events(path, sensor=(240, 180))
    np.testing.assert_array_equal(stream.events["t"], np.rint(ref[:, 0] * 1e6).astype(np.int64))
    np.testing.assert_array_equal(stream.events["x"], ref[:, 1])
    np.testing.assert_array_equal(stream.events["p"], ref[:, 3])


# --- faery cross-checks ---


def _faery_evt(path, dims, version):
    evt = pytest.importorskip("faery.extension").evt
    events, triggers = [], []
    with evt.Decoder(str(path), dims, version) as dec:
        for packet in dec:
            events += [packet["events"]] if "events" in packet else []
            triggers += [packet["triggers"]] if "triggers" in packet else []
    return np.concatenate(events), (np.concatenate(triggers) if triggers else np.empty(0))


def _same(ours, theirs):
    for a, b in (("x", "x"), ("y", "y"), ("t", "t"), ("p", "on")):
        np.testing.assert_array_equal(ours[a].astype(np.int64), theirs[b].astype(np.int64))


def test_faery_real_evt2(real_events_dir):
    path = real_events_dir / "evt2_sparklers_gen3_640x480.raw"
    theirs, _ = _faery_evt(path, (640, 480), "evt2")
    ours, _ = read_events(path, sensor=(640, 480))
    _same(ours.events, theirs)


def test_faery_real_evt3_bag(real_events_dir, tmp_path):
    from rosbags.rosbag1 import Reader

    from evpr.events.readers.rosbag1 import EVENT_PACKET, typestore

    bag = real_events_dir / "ros1_event_packets_evt3_640x480.bag"
    store = typestore()
    with Reader(bag) as reader:
        payload = b"".join(
            store.deserialize_ros1(raw, EVENT_PACKET).events.tobytes()
            for _c, _t, raw in reader.messages()
        )
    raw = tmp_path / "joined.raw"
    raw.write_bytes(b"% evt 3.0\n% format EVT3;width=640;height=480\n" + payload)
    theirs, their_triggers = _faery_evt(raw, (640, 480), "evt3")
    ours, _ = read_events(bag)
    _same(ours.events, theirs)
    src = open_events(bag)
    list(src.chunks)
    np.testing.assert_array_equal(src.extra["triggers"]["t"], their_triggers["t"].astype(np.int64))


def test_faery_real_aedat4(real_events_dir):
    faery = pytest.importorskip("faery")
    path = real_events_dir / "dvxplorer_320x240.aedat4"
    theirs = np.concatenate(list(faery.events_stream_from_file(path)))
    ours, _ = read_events(path)
    _same(ours.events, theirs)


@pytest.mark.parametrize("version", ["evt3", "evt2"])
def test_faery_encoded_vectors(tmp_path, version):
    """faery's encoder writes EVT3 vectors (VECT_BASE_X, VECT_12, VECT_8): decode them."""
    evt = pytest.importorskip("faery.extension").evt
    rng = np.random.default_rng(5)
    g, w, h = 2_000, 1280, 720  # groups of 1..20 neighbours in a row at one t -> vectors
    k = rng.integers(1, 21, g)
    arr = np.zeros(int(k.sum()), dtype=[("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    # 12 s: faery's own decoder misses the 24-bit wraps of its encoder's files (it only counts
    # a TIME_HIGH step 4095 -> 0); ours handles them (test_readers_evt), so stay below one here
    arr["t"] = np.repeat(3_000_000 + np.sort(rng.integers(0, 12_000_000, g)), k)
    arr["x"] = (
        np.repeat(rng.integers(0, w - 20, g), k)
        + np.arange(k.sum())
        - np.repeat(np.cumsum(k) - k, k)
    )
    arr["y"] = np.repeat(rng.integers(0, h, g), k)
    arr["on"] = np.repeat(rng.integers(0, 2, g), k)
    path = tmp_path / f"f.{version}.raw"
    with evt.Encoder(str(path), version, True, (w, h), True) as enc:
        enc.write({"events": arr})
    if version == "evt3":
        types = set((np.frombuffer(path.read_bytes()[-2 * 5000 :], "<u2") >> 12).tolist())
        assert {0x3, 0x4, 0x5} <= types  # VECT_BASE_X, VECT_12, VECT_8 are really there
    ours, fmt = read_events(path)
    assert fmt == version
    theirs, _ = _faery_evt(path, None, None)
    _same(ours.events, theirs)
    order = np.lexsort((arr["on"], arr["x"], arr["y"], arr["t"]))  # vectors sort x in a row
    _same(ours.events, arr[order])


@pytest.mark.parametrize("version", ["evt3", "evt2"])
def test_faery_encoded_long_recording(tmp_path, version):
    """60 s from faery's encoder (three 24-bit wraps, absolute t0): ours restores every t."""
    evt = pytest.importorskip("faery.extension").evt
    rng = np.random.default_rng(6)
    n = 5_000
    arr = np.zeros(n, dtype=[("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    arr["t"] = 5_000_000_000 + np.sort(rng.integers(0, 60_000_000, n))
    arr["x"], arr["y"] = rng.integers(0, 640, n), rng.integers(0, 480, n)
    arr["on"] = rng.integers(0, 2, n)
    path = tmp_path / "long.raw"
    with evt.Encoder(str(path), version, False, (640, 480), True) as enc:
        enc.write({"events": arr})
    ours, _ = read_events(path)
    order = np.lexsort((arr["on"], arr["x"], arr["y"], arr["t"]))
    ours_order = np.lexsort(
        (ours.events["p"], ours.events["x"], ours.events["y"], ours.events["t"])
    )
    _same(ours.events[ours_order], arr[order])
