"""Reader API details: ROS bag topics and definitions, the EventArray stream, geometry parsing,
text quirks, empty recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evpr.cli import main as cli_main
from evpr.core.errors import EventFormatError, EventValidationError, EvprError
from evpr.events.readers import (
    encode_evt3,
    iter_dvs_event_arrays,
    iter_windows,
    parse_sensor,
    read_events,
)
from evpr.events.readers.rosbag1 import EVENT_ARRAY, EVENT_PACKET, MSG_DEFINITIONS, typestore
from evpr.events.types import EVENT_DTYPE

W, H = 346, 260


def _events(n=500, t0=1_587_000_000_000_000, seed=0):
    rng = np.random.default_rng(seed)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["t"] = t0 + np.sort(rng.integers(0, 100_000, n))
    ev["x"], ev["y"] = rng.integers(0, W, n), rng.integers(0, H, n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


def _mono_words(ev, time_base_ns: int) -> bytes:
    """A ``mono`` payload packed event by event with struct, from event_camera_codecs'
    layout (bit 63 polarity, 62..48 y, 47..32 x, 31..0 ns offset from ``time_base``)."""
    import struct

    return b"".join(
        struct.pack("<Q", int(e["p"]) << 63 | int(e["y"]) << 48 | int(e["x"]) << 32
                    | (int(e["t"]) * 1000 - time_base_ns))
        for e in ev
    )  # fmt: skip


def _array_msgs(store, ev, parts=4, **extra):
    time = store.types["builtin_interfaces/msg/Time"]
    header = store.types["std_msgs/msg/Header"]
    event = store.types["dvs_msgs/msg/Event"]
    array = store.types[EVENT_ARRAY]
    for i, part in enumerate(np.array_split(ev, parts)):
        t = int(part["t"][-1])
        evs = [
            event(
                x=int(e["x"]),
                y=int(e["y"]),
                polarity=bool(e["p"]),
                ts=time(sec=int(e["t"]) // 10**6, nanosec=int(e["t"]) % 10**6 * 1000),
            )
            for e in part
        ]
        stamp = time(sec=t // 10**6, nanosec=0)
        msg = array(
            header=header(seq=i, stamp=stamp, frame_id="davis"),
            height=H,
            width=W,
            events=evs,
            **extra,
        )
        yield t * 1000, msg


def _write_bag(path: Path, topics: dict[str, tuple[str, list]], store) -> None:
    from rosbags.rosbag1 import Writer

    with Writer(path) as writer:
        for topic, (msgtype, msgs) in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=store)
            for stamp, msg in msgs:
                writer.write(conn, stamp, store.serialize_ros1(msg, msgtype))


def test_iter_dvs_event_arrays(tmp_path):
    ev = _events()
    store = typestore()
    bag = tmp_path / "b.bag"
    _write_bag(bag, {"/dvs/events": (EVENT_ARRAY, list(_array_msgs(store, ev)))}, store)
    streams = list(iter_dvs_event_arrays(bag))
    assert len(streams) == 4
    assert all((s.width, s.height) == (W, H) for s in streams)
    np.testing.assert_array_equal(np.concatenate([s.events for s in streams]), ev)
    with pytest.raises(EventFormatError, match="/dvs/events") as exc:
        list(iter_dvs_event_arrays(bag, topic="/other"))
    assert str(bag) in str(exc.value)


def test_dvs_time_going_back_across_messages(tmp_path):
    ev = _events()
    store = typestore()
    msgs = list(_array_msgs(store, ev))
    bag = tmp_path / "b.bag"
    # bag order is record time: give the later events the earlier stamp
    swapped = [(msgs[0][0], msgs[1][1]), (msgs[1][0], msgs[0][1])]
    _write_bag(bag, {"/dvs/events": (EVENT_ARRAY, swapped)}, store)
    with pytest.raises(EventValidationError, match="before the previous message"):
        list(iter_dvs_event_arrays(bag))
    with pytest.raises(EventValidationError, match="decrease"):
        read_events(bag)


def test_dvs_bag_with_another_definition(tmp_path):
    """A definition with another md5 is decoded with rosbags from the bag's own definition."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    for name, text in MSG_DEFINITIONS.items():
        if name == EVENT_ARRAY:
            text += "string camera\n"
        types.update(get_types_from_msg(text, name))
    store.register(types)
    ev = _events()
    bag = tmp_path / "v.bag"
    _write_bag(bag, {"/dvs/events": (EVENT_ARRAY, list(_array_msgs(store, ev, camera="x")))}, store)
    stream, fmt = read_events(bag)
    assert fmt == "rosbag1-dvs"
    np.testing.assert_array_equal(stream.events, ev)


def test_bag_topic_choice(tmp_path):
    ev, ev2 = _events(seed=1), _events(seed=2)
    store = typestore()
    bag = tmp_path / "two.bag"
    _write_bag(
        bag,
        {
            "/left/events": (EVENT_ARRAY, list(_array_msgs(store, ev))),
            "/right/events": (EVENT_ARRAY, list(_array_msgs(store, ev2))),
        },
        store,
    )
    with pytest.raises(EventFormatError, match="several event topics"):
        read_events(bag)
    stream, _ = read_events(bag, topic="/right/events")
    np.testing.assert_array_equal(stream.events, ev2)
    assert sum(len(s) for s in iter_windows(bag, 10_000, topic="/left/events")) == len(ev)


def test_bag_without_events_and_bad_encoding(tmp_path):
    store = typestore()
    time = store.types["builtin_interfaces/msg/Time"]
    header = store.types["std_msgs/msg/Header"](seq=0, stamp=time(sec=1, nanosec=0), frame_id="")
    packet = store.types[EVENT_PACKET]
    msg = packet(
        header=header,
        height=H,
        width=W,
        seq=0,
        time_base=0,
        encoding="libcaer_cmp",
        is_bigendian=False,
        events=np.zeros(8, np.uint8),
    )
    bag = tmp_path / "cmp.bag"
    _write_bag(bag, {"/event_camera/events": (EVENT_PACKET, [(10**9, msg)])}, store)
    with pytest.raises(EventFormatError, match="'libcaer_cmp' is not supported"):
        read_events(bag)
    packets = [
        (10**9 + i, packet(header=header, height=H, width=W, seq=i, time_base=int(part["t"][0]) * 1000,
                           encoding="mono", is_bigendian=False,
                           events=np.frombuffer(_mono_words(part, int(part["t"][0]) * 1000), np.uint8)))
        for i, part in enumerate(np.array_split(_events(300), 3))
    ]  # fmt: skip
    bag = tmp_path / "mono.bag"
    _write_bag(bag, {"/event_camera/events": (EVENT_PACKET, packets)}, store)
    stream, fmt = read_events(bag)
    assert fmt == "rosbag1-mono" and (stream.width, stream.height) == (W, H)
    np.testing.assert_array_equal(stream.events, _events(300))
    empty = tmp_path / "none.bag"
    _write_bag(empty, {"/imu": ("std_msgs/msg/Header", [(10**9, header)])}, store)
    with pytest.raises(EventFormatError, match="no event topic"):
        read_events(empty)


@pytest.mark.parametrize(
    ("text", "expected"),
    [("640x480", (640, 480)), (" 346 X 260 ", (346, 260)), ((320, 240), (320, 240)), (None, None)],
)
def test_parse_sensor(text, expected):
    assert parse_sensor(text) == expected


@pytest.mark.parametrize("bad", ["640", "0x480", "axb", (1,), "640x480x3"])
def test_parse_sensor_bad(bad):
    with pytest.raises(EventFormatError, match="invalid sensor"):
        parse_sensor(bad)


def test_text_comments_and_signed_polarity(tmp_path):
    path = tmp_path / "e.txt"
    path.write_text("# t x y p\n0.000001 1 2 1\n\n0.5 3 4 -1\n# end\n1.25 5 6 0\n")
    stream, fmt = read_events(path, sensor="10x10")
    assert fmt == "text"
    assert stream.events.tolist() == [(1, 2, 1, 1), (3, 4, 500_000, 0), (5, 6, 1_250_000, 0)]


def test_raw_header_only(tmp_path):
    path = tmp_path / "h.raw"
    path.write_bytes(b"% evt 3.0\n% geometry 640x480\n")
    with pytest.raises(EventFormatError, match="empty"):
        read_events(path)
    nover = tmp_path / "n.raw"
    nover.write_bytes(b"% date today\n" + bytes(100))
    with pytest.raises(EventFormatError, match="does not say the encoding"):
        read_events(nover)


def test_zero_events_recording(tmp_path, capsys):
    path = tmp_path / "z.npz"
    np.savez(path, events=np.empty(0, EVENT_DTYPE), width=W, height=H)
    stream, _ = read_events(path)
    assert len(stream) == 0 and list(iter_windows(path, 1000)) == []
    assert cli_main(["events", "info", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["events"] == 0 and out["t_first_us"] is None and out["on"] == 0


def test_window_length_must_be_positive(tmp_path):
    path = tmp_path / "e.raw"
    path.write_bytes(encode_evt3(_events(), W, H))
    with pytest.raises(EvprError, match="positive"):
        list(iter_windows(path, 0))


def test_geometry_conflict_keeps_the_files(tmp_path, caplog):
    path = tmp_path / "e.raw"
    path.write_bytes(encode_evt3(_events(), W, H))
    stream, _ = read_events(path, sensor=(640, 480))
    assert (stream.width, stream.height) == (W, H)
    assert "ignoring the given 640x480" in caplog.text
