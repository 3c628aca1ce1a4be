"""ROS2 bags (#15): sqlite3 and MCAP storage, ``event_camera_msgs/EventPacket`` and
``dvs_msgs/EventArray``, written with rosbags here and read with no flags."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.errors import EventFormatError
from evpr.events.readers import open_events, read_events
from evpr.events.readers.rosbag1 import EVENT_ARRAY, EVENT_PACKET, LEGACY_PACKET
from evpr.events.readers.rosbag2 import typestore

pytest.importorskip("rosbags.rosbag2")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

STORAGES = [StoragePlugin.SQLITE3, StoragePlugin.MCAP]
BAG1 = "ros1_event_packets_evt3_640x480.bag"


def _header(store, sec: int):
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    return Header(stamp=Time(sec=sec, nanosec=0), frame_id="camera")


def _ros1_payloads(real_events_dir) -> list[bytes]:
    from rosbags.rosbag1 import Reader

    from evpr.events.readers.rosbag1 import typestore as ros1_store

    store = ros1_store()
    with Reader(real_events_dir / BAG1) as reader:
        conns = [c for c in reader.connections if c.msgtype == EVENT_PACKET]
        return [
            store.deserialize_ros1(raw, EVENT_PACKET).events.tobytes()
            for _c, _t, raw in reader.messages(connections=conns)
        ]


@pytest.mark.parametrize("storage", STORAGES, ids=lambda s: s.name.lower())
def test_event_packets_of_a_real_recording(tmp_path, real_events_dir, storage):
    """The real Prophesee recording's EVT 3.0 packets, re-recorded as a ROS2 bag: the same
    343,474 events as the ROS1 bag, geometry from the messages."""
    store = typestore()
    T = store.types[EVENT_PACKET]
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=storage) as w:
        conn = w.add_connection("/event_camera/events", EVENT_PACKET, typestore=store)
        for i, payload in enumerate(_ros1_payloads(real_events_dir)):
            msg = T(
                header=_header(store, i),
                height=480,
                width=640,
                seq=i,
                time_base=0,
                encoding="evt3",
                is_bigendian=False,
                events=np.frombuffer(payload, np.uint8),
            )
            w.write(conn, 1_000 + i, store.serialize_cdr(msg, EVENT_PACKET))
    ref, _ = read_events(real_events_dir / BAG1)
    for path in (bag, next(bag.glob("*.db3"), None) or next(bag.glob("*.mcap"))):
        stream, fmt = read_events(path)
        assert fmt == "rosbag2-evt3" and (stream.width, stream.height) == (640, 480)
        assert len(stream) == 343_474
        np.testing.assert_array_equal(stream.events, ref.events)
    src = open_events(bag)
    assert src.extra["topic"] == "/event_camera/events"
    assert src.extra["storage"] == [storage.name.lower().replace("sqlite3", "db3")]


@pytest.mark.parametrize("storage", STORAGES, ids=lambda s: s.name.lower())
def test_dvs_event_arrays(tmp_path, storage):
    store = typestore()
    Arr, Ev = store.types[EVENT_ARRAY], store.types["dvs_msgs/msg/Event"]
    Time = store.types["builtin_interfaces/msg/Time"]
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 2_000_000, 600)) + 1_700_000_000_000_000
    xs, ys, ps = rng.integers(0, 346, 600), rng.integers(0, 260, 600), rng.integers(0, 2, 600)
    bag = tmp_path / "dvs"
    with Writer(bag, version=9, storage_plugin=storage) as w:
        conn = w.add_connection("/dvs/events", EVENT_ARRAY, typestore=store)
        for k in range(3):
            sl = slice(200 * k, 200 * (k + 1))
            evs = [
                Ev(x=int(x), y=int(y), ts=Time(sec=int(tt // 1_000_000), nanosec=int(tt % 1_000_000) * 1000), polarity=bool(p))
                for x, y, tt, p in zip(xs[sl], ys[sl], t[sl], ps[sl], strict=True)
            ]  # fmt: skip
            msg = Arr(header=_header(store, k), height=260, width=346, events=evs)
            w.write(conn, 1_000 + k, store.serialize_cdr(msg, EVENT_ARRAY))
    stream, fmt = read_events(bag)
    assert fmt == "rosbag2-dvs" and (stream.width, stream.height) == (346, 260)
    np.testing.assert_array_equal(stream.events["t"], t)
    np.testing.assert_array_equal(stream.events["x"], xs)
    np.testing.assert_array_equal(stream.events["p"], ps)


def _mono_events(n: int, seed: int = 0) -> np.ndarray:
    from evpr.events.types import EVENT_DTYPE

    rng = np.random.default_rng(seed)
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = 1_639_872_000_000_000 + np.sort(rng.integers(0, 3_000_000, n))
    ev["x"], ev["y"], ev["p"] = (
        rng.integers(0, 640, n),
        rng.integers(0, 480, n),
        rng.integers(0, 2, n),
    )
    return ev


def _mono_payload(ev: np.ndarray, base_ns: int, big_endian: bool) -> np.ndarray:
    """Packed event by event with struct from event_camera_codecs' ``mono`` layout (bit 63
    polarity, 62..48 y, 47..32 x, 31..0 ns offset from ``time_base``), not by our encoder."""
    import struct

    fmt = ">Q" if big_endian else "<Q"
    words = [int(e["p"]) << 63 | int(e["y"]) << 48 | int(e["x"]) << 32 | (int(e["t"]) * 1000 - base_ns) for e in ev]  # fmt: skip
    return np.frombuffer(b"".join(struct.pack(fmt, w) for w in words), np.uint8)


@pytest.mark.parametrize("storage", STORAGES, ids=lambda s: s.name.lower())
@pytest.mark.parametrize("msgtype", [EVENT_PACKET, LEGACY_PACKET], ids=["packet", "legacy"])
@pytest.mark.parametrize("big_endian", [False, True], ids=["le", "be"])
def test_mono_event_packets(tmp_path, storage, msgtype, big_endian):
    """``mono`` packets (libcaer drivers): each packet's ns offsets from its own time_base,
    here three packets of one second each; also under the message's earlier name."""
    store = typestore()
    T = store.types[msgtype]
    ev = _mono_events(900)
    bag = tmp_path / "mono"
    with Writer(bag, version=9, storage_plugin=storage) as w:
        conn = w.add_connection("/event_camera/events", msgtype, typestore=store)
        for k in range(3):
            part = ev[(ev["t"] - ev["t"][0]) // 1_000_000 == k]
            base = (int(ev["t"][0]) + k * 1_000_000) * 1000
            msg = T(header=_header(store, k), height=480, width=640, seq=k, time_base=base,
                    encoding="mono", is_bigendian=big_endian,
                    events=_mono_payload(part, base, big_endian))  # fmt: skip
            w.write(conn, 1_000 + k, store.serialize_cdr(msg, msgtype))
    stream, fmt = read_events(bag)
    assert fmt == "rosbag2-mono" and (stream.width, stream.height) == (640, 480)
    np.testing.assert_array_equal(stream.events, ev)


def test_mono_rounds_nanoseconds_and_refuses_partial_words():
    from evpr.events.readers.mono import decode_mono, encode_mono

    words = np.array([(1 << 63) | (7 << 48) | (5 << 32) | 1499, (3 << 32) | 1500], "<u8")
    ev = decode_mono(words.tobytes(), 10_000)
    assert ev["t"].tolist() == [11, 12] and ev["x"].tolist() == [5, 3]
    assert ev["y"].tolist() == [7, 0] and ev["p"].tolist() == [1, 0]
    again = decode_mono(encode_mono(ev, 0), 0)
    np.testing.assert_array_equal(again, ev)
    with pytest.raises(EventFormatError, match="not whole 8-byte events"):
        decode_mono(b"\0" * 12, 0)


def test_not_a_bag_and_other_encodings(tmp_path):
    store = typestore()
    T = store.types[EVENT_PACKET]
    bag = tmp_path / "cmp"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/event_camera/events", EVENT_PACKET, typestore=store)
        msg = T(header=_header(store, 0), height=480, width=640, seq=0, time_base=0,
                encoding="libcaer_cmp", is_bigendian=False, events=np.zeros(8, np.uint8))  # fmt: skip
        w.write(conn, 1, store.serialize_cdr(msg, EVENT_PACKET))
    with pytest.raises(EventFormatError, match="encoding 'libcaer_cmp' is not supported"):
        read_events(bag)
    (tmp_path / "empty").mkdir()
    with pytest.raises(EventFormatError, match="directory"):
        read_events(tmp_path / "empty")
