"""ROS1 bags, read with ``rosbags`` (no ROS install): two event message types.

- ``dvs_msgs/EventArray`` (rpg_dvs_ros; what Brisbane-Event-VPR ships on ``/dvs/events``):
  ``Header header, uint32 height, uint32 width, Event[] events`` with
  ``Event = uint16 x, uint16 y, time ts, bool polarity``. Times are ROS times (Unix epoch),
  converted to µs (nanoseconds rounded to the nearest µs). When the bag's definition has the
  md5 of ours, messages are decoded straight from their bytes with numpy (13 bytes an event);
  otherwise with rosbags' generic deserialiser, from the bag's own definition.
- ``event_camera_msgs/EventPacket`` (metavision_driver / event_camera_codecs; also under its
  earlier name ``event_array_msgs/EventArray``) with ``encoding`` ``evt3``, ``evt2`` or
  ``evt21``: the packets' ``events`` bytes, joined in order, are one EVT stream, decoded with
  one stateful decoder (time wraps and the vector state carry across packets). Times are the
  sensor clock in µs (``time_base`` is not added). With ``encoding`` ``mono`` (libcaer
  drivers) each packet is 8-byte events with ns offsets from its own ``time_base``
  (:mod:`evpr.events.readers.mono`).

Geometry comes from the messages' ``width`` / ``height`` (else ``sensor``). Messages are
read in bag order, one at a time: the readers stream.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.readers._common import Sensor, Source, joined, resolve_geometry
from evpr.events.readers.prophesee_raw import make_decoder
from evpr.events.types import EVENT_DTYPE, EventStream, validate_events

EVENT_ARRAY = "dvs_msgs/msg/EventArray"
EVENT_PACKET = "event_camera_msgs/msg/EventPacket"
#: the same message under its earlier name (event_array_msgs, before event_camera_msgs)
LEGACY_PACKET = "event_array_msgs/msg/EventArray"
PACKET_TYPES = (EVENT_PACKET, LEGACY_PACKET)

#: message definitions (ROS1 .msg text), registered in a rosbags typestore
MSG_DEFINITIONS = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    EVENT_ARRAY: "Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n",
    EVENT_PACKET: (
        "Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
}
MSG_DEFINITIONS[LEGACY_PACKET] = MSG_DEFINITIONS[EVENT_PACKET]
#: ROS1 md5 sums of the definitions above (as rosbags computes them)
MD5 = {
    EVENT_ARRAY: "5e8beee5a6c107e504c2e78903c224b8",
    EVENT_PACKET: "8a6101b351a64529ac77bd8b71074e52",
}
MD5[LEGACY_PACKET] = MD5[EVENT_PACKET]
DEFAULT_TOPICS = ("/dvs/events", "/event_camera/events")
#: EventPacket encodings read (event_camera_codecs names)
PACKET_ENCODINGS = ("evt3", "evt2", "evt21", "mono")
#: EventPacket payloads are joined up to this size before decoding (the stream is the same)
PACKET_BATCH_BYTES = 1 << 20

_RAW_EVENT = np.dtype(
    {
        "names": ["x", "y", "sec", "nsec", "p"],
        "formats": ["<u2", "<u2", "<u4", "<u4", "u1"],
        "offsets": [0, 2, 4, 8, 12],
        "itemsize": 13,
    }
)


def typestore():
    """A ROS1 Noetic typestore with the event message types registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    for name, text in MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _open_reader(path: Path):
    from rosbags.rosbag1 import Reader, ReaderError

    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as exc:
        raise EventFormatError(
            f"{path}: not a readable ROS1 bag ({exc}); if the recording was interrupted, "
            "reindex it first (rosbag reindex)"
        ) from None
    return reader


def _select(reader, path: Path, topic: str | None, types: tuple[str, ...]):
    conns = [c for c in reader.connections if c.msgtype in types]
    if topic is not None:
        picked = [c for c in conns if c.topic == topic]
        if not picked:
            raise EventFormatError(
                f"{path}: no {' or '.join(types)} messages on topic {topic!r}; the bag has "
                + ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections)
            )
        return picked
    topics = sorted({c.topic for c in conns})
    if not topics:
        raise EventFormatError(
            f"{path}: the bag has no event topic ({', '.join(types)}); it has "
            + (", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "nothing")
        )
    chosen = next(
        (t for t in DEFAULT_TOPICS if t in topics), topics[0] if len(topics) == 1 else None
    )
    if chosen is None:
        raise EventFormatError(f"{path}: several event topics ({', '.join(topics)}); pass topic=")
    return [c for c in conns if c.topic == chosen]


def bag_messages(
    reader, conns, path: Path, what: str = "ROS1 bag", errors: tuple = ()
) -> Iterator[tuple[object, bytes]]:
    """``(connection, raw bytes)`` of ``conns`` in bag order (a ROS1 or ROS2 reader); a read
    error (``errors``, plus OSError / ValueError / KeyError) is an :class:`EventFormatError`."""
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, _stamp, raw = next(it)
        except StopIteration:
            return
        except (*errors, OSError, ValueError, KeyError) as exc:
            raise EventFormatError(f"{path}: truncated or corrupt {what} ({exc})") from None
        yield conn, raw


def _messages(reader, conns, path: Path) -> Iterator[tuple[object, bytes]]:
    from rosbags.rosbag1 import ReaderError

    return bag_messages(reader, conns, path, "ROS1 bag", (ReaderError,))


def _event_array_fast(raw: bytes, path: Path) -> tuple[int, int, np.ndarray]:
    """``(width, height, events)`` from the ROS1 bytes of a ``dvs_msgs/EventArray``."""
    try:
        (flen,) = np.frombuffer(raw, "<u4", 1, 12)
        off = 16 + int(flen)
        height, width, n = (int(v) for v in np.frombuffer(raw, "<u4", 3, off))
        off += 12
        if off + 13 * n != len(raw):
            raise ValueError(f"{len(raw)} bytes for {n} events")
        rec = np.frombuffer(raw, _RAW_EVENT, n, off)
    except ValueError as exc:
        raise EventFormatError(f"{path}: malformed dvs_msgs/EventArray message ({exc})") from None
    out = np.empty(n, dtype=EVENT_DTYPE)
    out["x"], out["y"], out["p"] = rec["x"], rec["y"], rec["p"] > 0
    out["t"] = (
        rec["sec"].astype(np.int64) * 1_000_000 + (rec["nsec"].astype(np.int64) + 500) // 1000
    )
    return width, height, out


def event_array_generic(msg) -> tuple[int, int, np.ndarray]:
    """``(width, height, events)`` of a deserialised EventArray (ROS1 or ROS2: ``ts`` has
    ``sec`` and ``nanosec``)."""
    evs = msg.events
    out = np.empty(len(evs), dtype=EVENT_DTYPE)
    out["x"] = [e.x for e in evs]
    out["y"] = [e.y for e in evs]
    out["t"] = [e.ts.sec * 1_000_000 + (e.ts.nanosec + 500) // 1000 for e in evs]
    out["p"] = [bool(e.polarity) for e in evs]
    return int(msg.width), int(msg.height), out


def _store_for(conn):
    """Our typestore when the bag's definition is ours (same md5), else one from the bag's."""
    if conn.digest == MD5.get(conn.msgtype):
        return typestore()
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
    return store


def _array_decoder(conn, path: Path):
    """A function raw bytes -> (width, height, events) for one EventArray connection."""
    if conn.digest == MD5[EVENT_ARRAY]:
        return lambda raw: _event_array_fast(raw, path)
    store = _store_for(conn)
    return lambda raw: event_array_generic(store.deserialize_ros1(raw, conn.msgtype))


def iter_dvs_event_arrays(
    bag_path: str | Path, topic: str = "/dvs/events", sensor: Sensor | None = None
) -> Iterator[EventStream]:
    """Stream the ``dvs_msgs/EventArray`` messages of a ROS1 bag, one EventStream each.

    Args:
        bag_path: the ``.bag`` file (e.g. a Brisbane-Event-VPR recording).
        topic: the event topic (``/dvs/events`` in Brisbane-Event-VPR).
        sensor: ``(width, height)`` used only when the messages carry 0 x 0.

    Yields:
        Validated canonical events of each message (t in absolute µs) with the geometry.

    Raises:
        EventFormatError: unreadable bag, missing topic, malformed message.
        EventValidationError: events outside the sensor, or time going back across messages.
    """
    path = Path(bag_path)
    reader = _open_reader(path)
    try:
        conns = _select(reader, path, topic, (EVENT_ARRAY,))
        decoders = {c.id: _array_decoder(c, path) for c in conns}
        last_t, geometry = None, None
        for index, (conn, raw) in enumerate(_messages(reader, conns, path)):
            w, h, ev = decoders[conn.id](raw)
            if geometry is None or (w and h and (w, h) != geometry):
                geometry = resolve_geometry(
                    path, "ROS1 EventArray", (w, h) if w and h else None, sensor
                )
            w, h = geometry
            try:
                ev = validate_events(ev, w, h)
            except EventValidationError as exc:
                raise EventValidationError(
                    f"{path}: message {index} on {conn.topic}: {exc}"
                ) from None
            if ev.size:
                if last_t is not None and int(ev["t"][0]) < last_t:
                    raise EventValidationError(
                        f"{path}: message {index} on {conn.topic} starts at {int(ev['t'][0])} us, "
                        f"before the previous message's last event ({last_t} us)"
                    )
                last_t = int(ev["t"][-1])
            yield EventStream(ev, w, h)
    finally:
        reader.close()


def open_bag(path: Path, sensor: Sensor | None = None, topic: str | None = None) -> Source:
    """Open a ROS1 bag with EventArray or EventPacket (evt2 / evt21 / evt3 / mono) messages."""
    reader = _open_reader(path)
    try:
        conns = _select(reader, path, topic, (EVENT_ARRAY, *PACKET_TYPES))
        first = next(_messages(reader, conns, path), None)
        if first is None:
            raise EventFormatError(f"{path}: the event topic {conns[0].topic} has no messages")
        if conns[0].msgtype == EVENT_ARRAY:
            w, h, _ = _array_decoder(first[0], path)(first[1])
            fmt, encoding, store = "rosbag1-dvs", None, None
        else:
            store = _store_for(first[0])
            msgtype = conns[0].msgtype
            msg = store.deserialize_ros1(first[1], msgtype)
            encoding = str(msg.encoding).lower()
            if encoding not in PACKET_ENCODINGS:
                raise EventFormatError(
                    f"{path}: EventPacket encoding {msg.encoding!r} is not supported "
                    f"({', '.join(PACKET_ENCODINGS)})"
                )
            w, h, fmt = int(msg.width), int(msg.height), f"rosbag1-{encoding}"
    except BaseException:
        reader.close()
        raise
    width, height = resolve_geometry(path, "ROS1 bag", (w, h) if w and h else None, sensor)
    src = Source(fmt, width, height, iter(()))
    src.extra["topic"] = conns[0].topic
    if encoding is None:
        src.chunks = _array_chunks(reader, conns, path)
    else:
        src.chunks = packet_chunks(
            _messages(reader, conns, path),
            path,
            lambda raw: store.deserialize_ros1(raw, msgtype),
            encoding,
            width,
            height,
            src,
            reader.close,
        )
    return src


def _array_chunks(reader, conns, path: Path) -> Iterator[np.ndarray]:
    try:
        decoders = {c.id: _array_decoder(c, path) for c in conns}
        for conn, raw in _messages(reader, conns, path):
            yield decoders[conn.id](raw)[2]
    finally:
        reader.close()


def packet_chunks(
    messages: Iterator[tuple[object, bytes]],
    path: Path,
    deserialize,
    encoding: str,
    width: int,
    height: int,
    src: Source,
    close,
) -> Iterator[np.ndarray]:
    """Events of EventPacket messages (ROS1 or ROS2): their ``events`` bytes joined into one
    EVT stream, decoded in batches of :data:`PACKET_BATCH_BYTES` by one stateful decoder.

    Args:
        messages: ``(connection, raw bytes)`` in bag order; deserialize: raw -> message.
        close: called at the end (the bag reader's ``close``).
    """
    if encoding == "mono":
        yield from _mono_chunks(messages, path, deserialize, src, close)
        return
    decoder = make_decoder(encoding, width, height)
    pending: list[bytes] = []
    size = 0
    try:
        for i, (_conn, raw) in enumerate(messages):
            msg = deserialize(raw)
            if str(msg.encoding).lower() != encoding:
                raise EventFormatError(
                    f"{path}: packet {i} has encoding {msg.encoding!r}, the first had {encoding!r}"
                )
            if i == 0:
                src.extra["time_base"] = int(msg.time_base)
            pending.append(np.asarray(msg.events, dtype=np.uint8).tobytes())
            size += len(pending[-1])
            if size >= PACKET_BATCH_BYTES:  # decode packets in batches: same stream, less overhead
                yield decoder.decode(b"".join(pending))
                pending, size = [], 0
        if pending:
            yield decoder.decode(b"".join(pending))
        try:
            decoder.finish()
        except EventFormatError as exc:
            raise EventFormatError(f"{path}: {exc}") from None
        src.extra["triggers"] = decoder.trigger_array()
        src.extra["dropped_untimed"] = decoder.dropped_untimed
    finally:
        close()


def _mono_chunks(messages, path: Path, deserialize, src: Source, close) -> Iterator[np.ndarray]:
    """Events of ``mono`` EventPackets: each packet decoded on its own with its own
    ``time_base`` (:mod:`evpr.events.readers.mono`), packets joined up to
    :data:`PACKET_BATCH_BYTES` of payload (8 bytes an event) a chunk."""
    from evpr.events.readers.mono import WORD_BYTES, decode_mono

    def packets() -> Iterator[np.ndarray]:
        for i, (_conn, raw) in enumerate(messages):
            msg = deserialize(raw)
            if str(msg.encoding).lower() != "mono":
                raise EventFormatError(
                    f"{path}: packet {i} has encoding {msg.encoding!r}, the first had 'mono'"
                )
            if i == 0:
                src.extra["time_base"] = int(msg.time_base)
            payload = np.asarray(msg.events, dtype=np.uint8).tobytes()
            try:
                yield decode_mono(payload, int(msg.time_base), bool(msg.is_bigendian))
            except EventFormatError as exc:
                raise EventFormatError(f"{path}: packet {i}: {exc}") from None

    try:
        yield from joined(packets(), PACKET_BATCH_BYTES // WORD_BYTES)
    finally:
        close()
