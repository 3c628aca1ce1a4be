"""ROS2 bags (sqlite3 ``.db3`` or MCAP), read with ``rosbags`` (no ROS install).

The ROS2 driver's standard message, ``event_camera_msgs/msg/EventPacket`` (``std_msgs/Header
header, uint32 height, uint32 width, uint64 seq, uint64 time_base, string encoding, bool
is_bigendian, uint8[] events``; also under its earlier name ``event_array_msgs/msg/EventArray``)
with ``encoding`` ``evt3``, ``evt2`` or ``evt21``: the packets' ``events`` bytes, joined in
order, are one EVT stream (as for ROS1 bags; times are the sensor clock in µs); with
``mono``, 8-byte events with ns offsets from each packet's ``time_base``. And ``dvs_msgs/msg/EventArray`` (``std_msgs/Header header, uint32 height,
uint32 width, Event[] events``, ``Event = uint16 x, uint16 y, builtin_interfaces/Time ts, bool
polarity``; times converted to µs, rounded).

A bag is its directory (``metadata.yaml`` beside the ``.db3`` / ``.mcap`` files); the path of
one of its storage files is taken as its directory. Geometry from the messages, else
``sensor``. Messages are read in bag order, one at a time.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import Sensor, Source, resolve_geometry
from evpr.events.readers.rosbag1 import (
    EVENT_ARRAY,
    EVENT_PACKET,
    LEGACY_PACKET,
    PACKET_ENCODINGS,
    PACKET_TYPES,
    _select,
    bag_messages,
    event_array_generic,
    packet_chunks,
)

#: message definitions (ROS2 .msg text), registered in a rosbags typestore
MSG_DEFINITIONS = {
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n",
    EVENT_ARRAY: "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n",
    EVENT_PACKET: (
        "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
}
MSG_DEFINITIONS[LEGACY_PACKET] = MSG_DEFINITIONS[EVENT_PACKET]


def typestore():
    """A ROS2 Humble typestore with the event message types registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def bag_directory(path: Path) -> Path | None:
    """The ROS2 bag ``path`` belongs to (a directory with ``metadata.yaml``), or None."""
    path = Path(path)
    if path.is_dir():
        return path if (path / "metadata.yaml").is_file() else None
    if path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return None


def _open_reader(bag: Path):
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(bag)
        reader.open()
    except Exception as exc:  # rosbags raises ReaderError, yaml and sqlite3 errors...
        raise EventFormatError(f"{bag}: not a readable ROS2 bag ({exc})") from None
    return reader


def _messages(reader, conns, bag: Path) -> Iterator[tuple[object, bytes]]:
    # any read error: rosbags' ReaderError, but also sqlite3 and MCAP parser errors
    return bag_messages(reader, conns, bag, "ROS2 bag", (Exception,))


def open_bag2(path: Path, sensor: Sensor | None = None, topic: str | None = None) -> Source:
    """Open a ROS2 bag with EventPacket (evt2 / evt21 / evt3 / mono) or EventArray messages."""
    bag = bag_directory(path)
    if bag is None:
        raise EventFormatError(f"{path}: not a ROS2 bag (no metadata.yaml beside it)")
    store = typestore()
    reader = _open_reader(bag)
    try:
        conns = _select(reader, bag, topic, (EVENT_ARRAY, *PACKET_TYPES))
        first = next(_messages(reader, conns, bag), None)
        if first is None:
            raise EventFormatError(f"{bag}: the event topic {conns[0].topic} has no messages")
        msgtype = conns[0].msgtype
        msg = store.deserialize_cdr(first[1], msgtype)
        w, h = int(msg.width), int(msg.height)
        encoding = None
        if msgtype in PACKET_TYPES:
            encoding = str(msg.encoding).lower()
            if encoding not in PACKET_ENCODINGS:
                raise EventFormatError(
                    f"{bag}: EventPacket encoding {msg.encoding!r} is not supported "
                    f"({', '.join(PACKET_ENCODINGS)})"
                )
        fmt = f"rosbag2-{encoding or 'dvs'}"
    except BaseException:
        reader.close()
        raise
    width, height = resolve_geometry(bag, "ROS2 bag", (w, h) if w and h else None, sensor)
    src = Source(fmt, width, height, iter(()))
    src.extra["topic"] = conns[0].topic
    src.extra["storage"] = sorted({p.suffix.lstrip(".") for p in bag.iterdir()} & {"db3", "mcap"})
    if encoding is None:

        def chunks() -> Iterator[np.ndarray]:
            try:
                for _conn, raw in _messages(reader, conns, bag):
                    yield event_array_generic(store.deserialize_cdr(raw, EVENT_ARRAY))[2]
            finally:
                reader.close()

        src.chunks = chunks()
    else:
        src.chunks = packet_chunks(
            _messages(reader, conns, bag),
            bag,
            lambda raw: store.deserialize_cdr(raw, msgtype),
            encoding,
            width,
            height,
            src,
            reader.close,
        )
    return src
