"""AEDAT 2.0 (jAER) and 3.1 (cAER) files (#15), written here record by record with ``struct``
from the formats' descriptions (jAER's DVS128 / DavisChip extractors, iniVation's AEDAT 3.1
specification), not with the readers' code, and read with no flags."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from evpr.cli import main as cli_main
from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.readers import detect_format, iter_windows, open_events, read_events
from evpr.events.types import EVENT_DTYPE


def _events(n: int, w: int, h: int, seed: int = 0, t0: int = 1_000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = t0 + np.sort(rng.integers(0, 2_000_000, n))
    ev["x"], ev["y"], ev["p"] = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    return ev


def _aedat2(path, records, chip: str | None):
    head = b"#!AER-DAT2.0\r\n# This is a raw AE data file - do not edit\r\n"
    head += b"# Data format is int32 address, int32 timestamp (8 bytes total)\r\n"
    if chip:
        head += f"# AEChip: {chip}\r\n".encode()
    path.write_bytes(head + b"".join(struct.pack(">II", a, t & 0xFFFFFFFF) for a, t in records))
    return path


def _davis_records(ev, w, h, noise=True):
    """jAER DAVIS addresses: y_raw bits 30..22, x_raw bits 21..12, polarity bit 11; jAER shows
    x mirrored and (0, 0) at the bottom left, so x_raw = W-1-x, y_raw = H-1-y (top-left y)."""
    out = []
    for i, e in enumerate(ev):
        xr, yr = w - 1 - int(e["x"]), h - 1 - int(e["y"])
        t = int(e["t"])
        if noise and i % 7 == 0:
            out.append(((1 << 31) | (yr << 22) | (xr << 12) | 0x3FF, t))  # an APS sample
        if noise and i % 11 == 0:
            out.append(((yr << 22) | (xr << 12) | (1 << 10), t))  # an external input event
        out.append(((yr << 22) | (xr << 12) | (int(e["p"]) << 11), t))
    return out


def test_aedat2_davis346(tmp_path):
    w, h = 346, 260
    ev = _events(3000, w, h)
    ev["t"] += (1 << 32) - 1_000_000  # the 32-bit counter wraps a second in
    path = _aedat2(
        tmp_path / "rec.aedat", _davis_records(ev, w, h), "eu.seebetter.ini.chips.davis.Davis346B"
    )
    assert detect_format(path) == "aedat2"
    stream, fmt = read_events(path)
    assert fmt == "aedat2" and (stream.width, stream.height) == (w, h)
    np.testing.assert_array_equal(stream.events, ev)
    src = open_events(path)
    assert src.extra["aedat_chip"] == "Davis346B" and src.extra["aedat_layout"] == "davis"


def test_aedat2_wraps_across_chunks(tmp_path, monkeypatch):
    import evpr.events.readers.aedat2 as aedat2

    monkeypatch.setattr(aedat2, "CHUNK_RECORDS", 256)
    ev = _events(2000, 240, 180, seed=1)
    ev["t"] += (1 << 32) - 700_000
    path = _aedat2(
        tmp_path / "r.aedat", _davis_records(ev, 240, 180), "eu.seebetter.ini.chips.davis.DAVIS240C"
    )
    windows = list(iter_windows(path, 100_000))
    got = np.concatenate([win.events for win in windows])
    np.testing.assert_array_equal(got, ev)
    assert (windows[0].width, windows[0].height) == (240, 180)


@pytest.mark.parametrize("chip", ["ch.unizh.ini.jaer.chip.retina.DVS128", None])
def test_aedat2_dvs128(tmp_path, chip):
    """DVS128: y_raw bits 14..8, x_raw bits 7..1, raw polarity 0 = ON; bit 15: external."""
    ev = _events(800, 128, 128, seed=2)
    records = []
    for i, e in enumerate(ev):
        a = (127 - int(e["y"])) << 8 | (127 - int(e["x"])) << 1 | (1 - int(e["p"]))
        if i % 9 == 0:
            records.append((0x8000, int(e["t"])))
        records.append((a, int(e["t"])))
    path = _aedat2(tmp_path / "dvs.aedat", records, chip)
    stream, _ = read_events(path)
    assert (stream.width, stream.height) == (128, 128)
    np.testing.assert_array_equal(stream.events, ev)


def test_aedat2_without_chip_geometry_from_bounds_or_sensor(tmp_path, caplog):
    ev = _events(2000, 346, 260, seed=3)
    path = _aedat2(tmp_path / "nochip.aedat", _davis_records(ev, 346, 260, noise=False), None)
    stream, _ = read_events(path)
    assert (stream.width, stream.height) == (346, 260)
    assert "inferred from the events' bounds" in caplog.text
    np.testing.assert_array_equal(stream.events, ev)
    # a sensor larger than the bounds: the mirror is about that sensor's edges
    big, _ = read_events(path, sensor="640x480")
    assert (big.width, big.height) == (640, 480)
    np.testing.assert_array_equal(big.events["x"], 639 - (345 - ev["x"].astype(int)))


def test_aedat2_errors(tmp_path):
    ev = _events(10, 346, 260)
    path = _aedat2(tmp_path / "t.aedat", _davis_records(ev, 346, 260), "Davis346B")
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(EventFormatError, match="truncated AEDAT 2.0"):
        read_events(path)
    small = _aedat2(tmp_path / "s.aedat", _davis_records(ev, 346, 260), "Davis240C")
    with pytest.raises(EventValidationError, match="corrupt aedat2 data or wrong sensor"):
        read_events(small)
    for version in (b"1.0", b"3.0"):
        old = tmp_path / f"v{version.decode()}.aedat"
        old.write_bytes(b"#!AER-DAT" + version + b"\r\n" + b"\0" * 16)
        with pytest.raises(EventFormatError, match="2.0, 3.1 and 4.0 are supported"):
            read_events(old)


def _packet(etype: int, source: int, size: int, overflow: int, body: bytes, n: int) -> bytes:
    return struct.pack("<hhiiiiii", etype, source, size, 4, overflow, n, n, n) + body


def _polarity(ev, valid=None) -> bytes:
    valid = np.ones(len(ev), bool) if valid is None else valid
    return b"".join(
        struct.pack("<Ii", int(e["x"]) << 17 | int(e["y"]) << 2 | int(e["p"]) << 1 | int(v), int(e["t"]) & 0x7FFFFFFF)
        for e, v in zip(ev, valid, strict=True)
    )  # fmt: skip


def _aedat31(path, packets, source_line="#Source 1: DAVIS240C", fmt="RAW"):
    head = f"#!AER-DAT3.1\r\n#Format: {fmt}\r\n{source_line}\r\n#-Source 0: DVS128\r\n"
    head += "#Start-Time: 2017-09-25 13:34:33 (TZ+0200)\r\n#!END-HEADER\r\n"
    path.write_bytes(head.encode() + b"".join(packets))
    return path


def test_aedat31_polarity_packets(tmp_path):
    """Polarity packets of source 1 (one past a timestamp overflow), an invalid event, a
    special packet, an IMU-sized packet and source 2's events, which are skipped."""
    ev = _events(1200, 240, 180, seed=4)
    ev["t"][800:] += 3 << 31
    valid = np.ones(1200, bool)
    valid[::13] = False
    parts = [
        _packet(0, 1, 8, 0, struct.pack("<Ii", 0, 0) * 2, 2),
        _packet(1, 1, 8, 0, _polarity(ev[:400], valid[:400]), 400),
        _packet(1, 2, 8, 0, _polarity(_events(50, 240, 180, seed=5)), 50),
        _packet(3, 1, 36, 0, b"\0" * 72, 2),
        _packet(1, 1, 8, 0, _polarity(ev[400:800], valid[400:800]), 400),
        _packet(1, 1, 8, 3, _polarity(ev[800:], valid[800:]), 400),
    ]
    path = _aedat31(tmp_path / "g.aedat", parts)
    assert detect_format(path) == "aedat31"
    stream, fmt = read_events(path)
    assert fmt == "aedat31" and (stream.width, stream.height) == (240, 180)
    np.testing.assert_array_equal(stream.events, ev[valid])
    assert open_events(path).extra["aedat_source"] == "DAVIS240C"


def test_aedat31_geometry_and_errors(tmp_path, caplog):
    ev = _events(100, 346, 260, seed=6)
    unknown = _aedat31(
        tmp_path / "u.aedat", [_packet(1, 1, 8, 0, _polarity(ev), 100)], "#Source 1: Camera"
    )
    stream, _ = read_events(unknown)
    assert (stream.width, stream.height) == (346, 260) and "bounds" in caplog.text
    assert read_events(unknown, sensor=(640, 480))[0].width == 640
    cut = tmp_path / "cut.aedat"
    cut.write_bytes(unknown.read_bytes()[:-5])
    with pytest.raises(EventFormatError, match="truncated AEDAT 3.1 packet"):
        read_events(cut)
    comp = _aedat31(tmp_path / "c.aedat", [], fmt="Compressed")
    with pytest.raises(EventFormatError, match="only RAW"):
        read_events(comp)


def test_events_info_cli(tmp_path, capsys):
    ev = _events(500, 346, 260, seed=7)
    path = _aedat2(
        tmp_path / "i.aedat", _davis_records(ev, 346, 260), "eu.seebetter.ini.chips.davis.Davis346B"
    )
    assert cli_main(["events", "info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["format"] == "aedat2" and info["events"] == 500
    assert (info["width"], info["height"]) == (346, 260)
