"""Round trips through every format: write synthetic events with the format's own writer
(numpy, h5py, pyarrow, rosbags, faery), read them back, compare; plus broken files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from evpr.cli import main as cli_main
from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.readers import (
    encode_evt2,
    encode_evt3,
    iter_window_bounds,
    iter_windows,
    open_events,
    read_events,
)
from evpr.events.readers.rosbag1 import EVENT_ARRAY, EVENT_PACKET, typestore
from evpr.events.types import EVENT_DTYPE

W, H = 346, 260
T0 = 1_587_000_000_123_456  # absolute µs, as Brisbane-Event-VPR timestamps are


def synthetic(n: int = 3000, seed: int = 0, t0: int = T0, span_us: int = 300_000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["t"] = t0 + np.sort(rng.integers(0, span_us, n))
    ev["x"] = rng.integers(0, W, n)
    ev["y"] = rng.integers(0, H, n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


# --- writers: path, events -> file (geometry is written where the format can carry it) ---


def w_npy(p: Path, ev):
    np.save(p, ev)


def w_npz_columns(p: Path, ev):
    np.savez(p, x=ev["x"], y=ev["y"], t=ev["t"], p=ev["p"], width=W, height=H)


def w_npz_structured(p: Path, ev):
    np.savez_compressed(p, events=ev, sensor_size=np.array([W, H]))


def w_text(p: Path, ev):
    # Event Camera Dataset layout: seconds with 9 decimals (exact to the µs)
    lines = [
        f"{t // 1_000_000}.{t % 1_000_000:06d}000 {x} {y} {q}"
        for t, x, y, q in zip(ev["t"].tolist(), ev["x"], ev["y"], ev["p"], strict=True)
    ]
    p.write_text("\n".join(lines) + "\n")


def w_evt2(p: Path, ev):
    p.write_bytes(encode_evt2(ev, W, H))


def w_evt3(p: Path, ev):
    p.write_bytes(encode_evt3(ev, W, H))


def w_hdf5_columns(p: Path, ev):
    import h5py

    with h5py.File(p, "w") as f:
        f.attrs["width"], f.attrs["height"] = W, H
        for k in ("x", "y", "t", "p"):
            f.create_dataset(k, data=ev[k], chunks=True, compression="gzip")


def w_hdf5_compound(p: Path, ev):
    import h5py

    with h5py.File(p, "w") as f:
        d = f.create_dataset("events", data=ev)
        d.attrs["width"], d.attrs["height"] = W, H


def w_hdf5_dsec(p: Path, ev):
    import h5py

    with h5py.File(p, "w") as f:
        g = f.create_group("events")
        for k in ("x", "y", "p"):
            g.create_dataset(k, data=ev[k])
        g.create_dataset("t", data=(ev["t"] - T0).astype(np.uint32))
        f.create_dataset("t_offset", data=np.int64(T0))
        f.attrs["sensor_size"] = (W, H)


def w_parquet(p: Path, ev):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(
        {
            "t": pa.array(ev["t"].astype(np.uint64)),
            "x": pa.array(ev["x"].astype(np.int16)),
            "y": pa.array(ev["y"].astype(np.int16)),
            "p": pa.array(ev["p"].astype(np.int8)),
        }
    ).replace_schema_metadata({"width": str(W), "height": str(H)})
    pq.write_table(table, p, row_group_size=700)


def _bag(p: Path, topic: str, msgtype: str, messages):
    from rosbags.rosbag1 import Writer

    store = typestore()
    with Writer(p) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for stamp_ns, msg in messages(store):
            writer.write(conn, stamp_ns, store.serialize_ros1(msg, msgtype))


def _header(store, seq, t_us):
    time = store.types["builtin_interfaces/msg/Time"]
    header = store.types["std_msgs/msg/Header"]
    return header(seq=seq, stamp=time(sec=t_us // 10**6, nanosec=t_us % 10**6 * 1000), frame_id="")


def w_bag_dvs(p: Path, ev):
    def messages(store):
        event = store.types["dvs_msgs/msg/Event"]
        array = store.types[EVENT_ARRAY]
        time = store.types["builtin_interfaces/msg/Time"]
        for i, part in enumerate(np.array_split(ev, 7)):
            evs = [
                event(
                    x=int(e["x"]),
                    y=int(e["y"]),
                    polarity=bool(e["p"]),
                    ts=time(sec=int(e["t"]) // 10**6, nanosec=int(e["t"]) % 10**6 * 1000),
                )
                for e in part
            ]
            t_us = int(part["t"][-1])
            yield t_us * 1000, array(header=_header(store, i, t_us), height=H, width=W, events=evs)

    _bag(p, "/dvs/events", EVENT_ARRAY, messages)


def _bag_packets(p: Path, ev, encoding: str, word: int):
    payload = (encode_evt3 if encoding == "evt3" else encode_evt2)(ev, W, H, header=False)
    words = len(payload) // word
    cuts = [
        0,
        *sorted(np.random.default_rng(1).choice(words, 9, replace=False) * word),
        len(payload),
    ]

    def messages(store):
        packet = store.types[EVENT_PACKET]
        for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
            yield (
                (10**9 + i * 10**6),
                packet(
                    header=_header(store, i, 10**6 + i),
                    height=H,
                    width=W,
                    seq=i,
                    time_base=0,
                    encoding=encoding,
                    is_bigendian=False,
                    events=np.frombuffer(payload[a:b], dtype=np.uint8),
                ),
            )

    _bag(p, "/event_camera/events", EVENT_PACKET, messages)


def w_bag_evt3(p: Path, ev):
    _bag_packets(p, ev, "evt3", 2)


def w_bag_evt2(p: Path, ev):
    _bag_packets(p, ev, "evt2", 4)


def w_aedat4(p: Path, ev):
    faery = pytest.importorskip("faery")
    arr = np.zeros(ev.size, dtype=faery.EVENTS_DTYPE)
    arr["t"], arr["x"], arr["y"], arr["on"] = ev["t"], ev["x"], ev["y"], ev["p"] > 0
    faery.events_stream_from_array(arr, (W, H)).to_file(p)


# name, file name, writer, format name, whether the file carries the geometry,
# whether the format keeps absolute time (packets carry the 24/34-bit sensor clock only)
CASES = [
    ("npy", "ev.npy", w_npy, "npy", False, True),
    ("npz-columns", "ev.npz", w_npz_columns, "npz", True, True),
    ("npz-structured", "ev.npz", w_npz_structured, "npz", True, True),
    ("text", "events.txt", w_text, "text", False, True),
    ("evt2", "ev.raw", w_evt2, "evt2", True, True),
    ("evt3", "ev.raw", w_evt3, "evt3", True, True),
    ("hdf5-columns", "ev.h5", w_hdf5_columns, "hdf5", True, True),
    ("hdf5-compound", "ev.hdf5", w_hdf5_compound, "hdf5", True, True),
    ("hdf5-dsec", "ev.h5", w_hdf5_dsec, "hdf5", True, True),
    ("parquet", "ev.parquet", w_parquet, "parquet", True, True),
    ("bag-dvs", "ev.bag", w_bag_dvs, "rosbag1-dvs", True, True),
    ("bag-evt3", "ev.bag", w_bag_evt3, "rosbag1-evt3", True, False),
    ("bag-evt2", "ev.bag", w_bag_evt2, "rosbag1-evt2", True, False),
    ("aedat4", "ev.aedat4", w_aedat4, "aedat4", True, True),
]
IDS = [c[0] for c in CASES]


@pytest.fixture(scope="module")
def events() -> np.ndarray:
    return synthetic()


@pytest.fixture(scope="module")
def written(events, tmp_path_factory):
    """Each case written once: name -> path."""
    out = {}
    for name, fname, writer, *_ in CASES:
        d = tmp_path_factory.mktemp(name)
        try:
            writer(d / fname, events)
        except pytest.skip.Exception:
            continue
        out[name] = d / fname
    return out


def _case_path(written, name):
    if name not in written:
        pytest.skip(f"no writer for {name} (faery missing)")
    return written[name]


def _expected(events, absolute):
    if absolute:
        return events
    out = events.copy()
    out["t"] = events["t"] - (int(events["t"][0]) >> 24 << 24)
    return out


@pytest.mark.parametrize(("name", "fname", "writer", "fmt", "has_geo", "absolute"), CASES, ids=IDS)
def test_round_trip(written, events, name, fname, writer, fmt, has_geo, absolute):
    path = _case_path(written, name)
    sensor = None if has_geo else (W, H)
    stream, got_fmt = read_events(path, sensor=sensor)
    assert got_fmt == fmt
    assert (stream.width, stream.height) == (W, H)
    assert stream.events.dtype == EVENT_DTYPE
    exp = _expected(events, absolute)
    if fmt == "rosbag1-evt2":  # EVT2 keeps 34 bits of time
        exp = events.copy()
        exp["t"] = events["t"] - (int(events["t"][0]) >> 34 << 34)
    np.testing.assert_array_equal(stream.events, exp)


@pytest.mark.parametrize("window_us", [1_000, 25_000, 1_000_000])
@pytest.mark.parametrize(
    "name", ["npy", "text", "evt3", "hdf5-columns", "parquet", "bag-dvs", "bag-evt3"]
)
def test_iter_windows_matches_read_events(written, name, window_us, monkeypatch):
    # small chunks so windows straddle chunk boundaries
    from evpr.events.readers import _common, hdf5, numpy_files, parquet, prophesee_raw, text

    monkeypatch.setattr(prophesee_raw, "CHUNK_BYTES", 1001)
    monkeypatch.setattr(text, "BLOCK_BYTES", 4093)
    for mod in (_common, hdf5, parquet):
        monkeypatch.setattr(mod, "CHUNK_EVENTS", 333)
    monkeypatch.setattr(numpy_files, "slices", lambda arr: _common.slices(arr, 333))
    path = _case_path(written, name)
    sensor = (W, H)
    whole, _ = read_events(path, sensor=sensor)
    t = whole.events["t"]
    got = list(iter_window_bounds(path, window_us, sensor=sensor))
    assert got[0][0] == t[0]
    for k, (a, b, s) in enumerate(got):
        assert (a, b) == (t[0] + k * window_us, t[0] + (k + 1) * window_us)
        lo, hi = np.searchsorted(t, [a, b], side="left")
        np.testing.assert_array_equal(s.events, whole.events[lo:hi])
        assert (s.width, s.height) == (W, H)
    assert got[-1][2].events["t"][-1] == t[-1]
    assert sum(len(s) for s in iter_windows(path, window_us, sensor=sensor)) == len(whole)


@pytest.mark.parametrize("name", ["npy", "text", "bag-dvs"])
def test_iter_windows_explicit_start(written, events, name):
    start = int(events["t"][100])
    wins = list(iter_window_bounds(written[name], 10_000, sensor=(W, H), t_start_us=start))
    assert wins[0][0] == start
    assert sum(len(s) for *_, s in wins) == len(events) - 100


# --- broken files ---

TRUNCATIONS = {  # name -> bytes kept (a cut every reader must notice)
    "npy": 0.5,
    "npz-columns": 0.5,
    "npz-structured": 0.5,
    "text": 0.5,
    "evt2": -3,
    "evt3": -1,
    "hdf5-columns": 0.5,
    "hdf5-compound": 0.5,
    "parquet": 0.5,
    "bag-dvs": 0.5,
    "bag-evt3": 0.6,
    "aedat4": 0.5,
}


@pytest.mark.parametrize("name", list(TRUNCATIONS))
def test_truncated(written, name, tmp_path):
    src = _case_path(written, name)
    data = src.read_bytes()
    keep = TRUNCATIONS[name]
    n = int(len(data) * keep) if isinstance(keep, float) else len(data) + keep
    if name == "text":
        n = data.index(b"\n", n) - 3  # inside a line
    bad = tmp_path / src.name
    bad.write_bytes(data[:n])
    with pytest.raises(EventFormatError) as exc:
        read_events(bad, sensor=(W, H))
    assert str(bad) in str(exc.value)


@pytest.mark.parametrize(
    "fname", [c[1] for c in CASES[:7]] + ["ev.h5", "ev.parquet", "ev.bag", "ev.aedat4", "x.dat"]
)
@pytest.mark.parametrize("kind", ["empty", "garbage"])
def test_empty_and_garbage(tmp_path, fname, kind):
    path = tmp_path / fname
    path.write_bytes(b"" if kind == "empty" else os.urandom(5000))
    with pytest.raises(EventFormatError) as exc:
        read_events(path, sensor=(W, H))
    assert str(path) in str(exc.value)
    assert ("empty" in str(exc.value).replace(str(path), "")) == (kind == "empty")


@pytest.mark.parametrize(
    ("magic", "fname"),
    [
        (b"\x93NUMPY", "a.npy"),
        (b"PK\x03\x04", "a.npz"),
        (b"\x89HDF\r\n\x1a\n", "a.h5"),
        (b"PAR1", "a.parquet"),
        (b"#!AER-DAT4.0\r\n", "a.aedat4"),
        (b"#ROSBAG V2.0\n", "a.bag"),
        (b"% evt 3.0\n", "a.raw"),
    ],
)
def test_magic_then_garbage(tmp_path, magic, fname):
    path = tmp_path / fname
    path.write_bytes(magic + os.urandom(3000))
    with pytest.raises(EventFormatError) as exc:
        read_events(path, sensor=(W, H))
    assert str(path) in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(EventFormatError, match="no such file"):
        read_events(tmp_path / "nope.raw")


@pytest.mark.parametrize("name", ["npy", "text"])
def test_geometry_from_bounds_with_a_warning(written, name, caplog):
    """No geometry in the file: the smallest common sensor holding the events, said loudly."""
    stream, _ = read_events(written[name])
    assert (stream.width, stream.height) == (W, H)  # 346x260: a DAVIS346's events
    assert "inferred from the events' bounds" in caplog.text
    stream, _ = read_events(written[name], sensor="400x300")  # --sensor still decides
    assert (stream.width, stream.height) == (400, 300)


@pytest.mark.parametrize(
    ("lines", "geometry", "how"),
    [
        (b"% plugin_name hal_plugin_gen41_evk3\n% system_ID 48\n", (1280, 720), "plugin_name"),
        (b"% plugin_name hal_plugin_imx636_evk4\n", (1280, 720), "plugin_name"),
        (b"% plugin_name hal_plugin_genx320_mp\n", (320, 320), "plugin_name"),
        (b"% plugin_name hal_plugin_gen3_fx3\n", (640, 480), "plugin_name"),
        (b"% system_ID 48\n", (1280, 720), "system_ID"),
        (b"% system_ID 0x34\n", (640, 512), "system_ID"),  # IMX637
        (b"% sensor_name IMX646\n", (1280, 720), "sensor_name"),
        (b"% system_ID 9999\n", (640, 480), "event bounds"),  # unknown: 346x260 -> VGA
        (b"", (640, 480), "event bounds"),
    ],
)
def test_raw_without_geometry_line(events, tmp_path, lines, geometry, how):
    """A RAW header without a geometry line (older Metavision): the sensor its plugin name,
    system ID or sensor name names, else the events' bounds; --sensor overrides both."""
    path = tmp_path / "old.raw"
    events = events[(events["x"] < geometry[0]) & (events["y"] < geometry[1])]
    data = encode_evt3(events, W, H)
    path.write_bytes(lines + b"% evt 3.0\n" + data[data.index(b"% end\n") + 6 :])
    src = open_events(path)
    assert (src.width, src.height) == geometry and how in src.extra["geometry_from"]
    stream, fmt = read_events(path)
    assert fmt == "evt3" and len(stream) == len(events) and stream.width == geometry[0]
    stream, _ = read_events(path, sensor="346x260")
    assert (stream.width, stream.height) == (346, 260) and len(stream) == len(events)


def test_outside_sensor(written):
    with pytest.raises(EventValidationError, match="outside the 100x100 sensor") as exc:
        read_events(written["npy"], sensor=(100, 100))
    assert str(written["npy"]) in str(exc.value)


def test_unsorted_and_sort(tmp_path, events):
    shuffled = events[np.random.default_rng(3).permutation(events.size)]
    path = tmp_path / "u.npz"
    np.savez(path, events=shuffled, width=W, height=H)
    with pytest.raises(EventValidationError, match="sort"):
        read_events(path)
    stream, _ = read_events(path, sort=True)
    np.testing.assert_array_equal(stream.events["t"], events["t"])


def test_float_seconds_and_aliases(tmp_path, events):
    path = tmp_path / "s.npz"
    np.savez(
        path,
        x=events["x"],
        y=events["y"],
        timestamp=events["t"] / 1e6,
        polarity=events["p"].astype(np.int8) * 2 - 1,
    )
    stream, _ = read_events(path, sensor=(W, H))
    np.testing.assert_array_equal(stream.events, events)


def test_plain_2d_npy_refused(tmp_path):
    path = tmp_path / "a.npy"
    np.save(path, np.zeros((10, 4)))
    with pytest.raises(EventFormatError, match="column order"):
        read_events(path, sensor=(W, H))


def test_cli_info_and_errors(written, events, capsys, tmp_path):
    import json

    assert cli_main(["events", "info", str(written["parquet"])]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == {
        "format": "parquet",
        "events": len(events),
        "t_first_us": int(events["t"][0]),
        "t_last_us": int(events["t"][-1]),
        "width": W,
        "height": H,
        "on": int(events["p"].sum()),
    }
    bad = tmp_path / "bad.raw"
    bad.write_bytes(b"\x00" * 17)
    assert cli_main(["events", "info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("version", "w", "h"), [("dat2", 640, 480), ("dat1", 304, 240)])
def test_prophesee_dat_written_by_faery(tmp_path, version, w, h):
    """Prophesee DAT v1 / v2 (#15): files faery writes are read exactly, geometry from the
    header, with no flags; a truncated one is an error naming it."""
    faery = pytest.importorskip("faery")
    rng = np.random.default_rng(3)
    n = 3000
    arr = np.zeros(n, dtype=faery.EVENTS_DTYPE)
    arr["t"] = np.sort(rng.integers(0, 5_000_000, n)) + 1_000
    arr["x"], arr["y"] = rng.integers(0, w, n), rng.integers(0, h, n)
    arr["on"] = rng.integers(0, 2, n) > 0
    path = tmp_path / "ev.dat"
    faery.events_stream_from_array(arr, (w, h)).to_file(path, version=version)
    stream, fmt = read_events(path)
    assert fmt == "dat" and (stream.width, stream.height) == (w, h)
    ev = stream.events
    np.testing.assert_array_equal(ev["t"], arr["t"].astype(np.int64))
    np.testing.assert_array_equal(ev["x"], arr["x"])
    np.testing.assert_array_equal(ev["y"], arr["y"])
    np.testing.assert_array_equal(ev["p"] > 0, arr["on"])
    cut = tmp_path / "cut.dat"
    cut.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(EventFormatError, match="truncated DAT"):
        read_events(cut)
