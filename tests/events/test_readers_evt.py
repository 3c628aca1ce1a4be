"""EVT 2.0 / 3.0 codecs word by word: vectors, time words, wraps, chunking, the chunk API."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.core.errors import EventFormatError, EventValidationError
from evpr.events.readers import (
    decode_evt2,
    decode_evt3,
    encode_evt2,
    encode_evt3,
    parse_raw_header,
)
from evpr.events.readers.evt2 import Evt2Decoder
from evpr.events.readers.evt3 import Evt3Decoder
from evpr.events.types import EVENT_DTYPE, make_events


def TH(v):  # noqa: N802 - EVT3 word constructors, named as in Prophesee's spec
    return 0x8000 | v


def TL(v):  # noqa: N802
    return 0x6000 | v


def Y(y):  # noqa: N802
    return y


def X(x, p):  # noqa: N802
    return 0x2000 | p << 11 | x


def BX(x, p):  # noqa: N802
    return 0x3000 | p << 11 | x


def V12(bits):  # noqa: N802
    return 0x4000 | bits


def V8(bits):  # noqa: N802
    return 0x5000 | bits


def TRIG(i, v):  # noqa: N802
    return 0xA000 | i << 8 | v


W3, H3 = 346, 260
EVT3_WORDS = [
    Y(5),
    X(1, 1),  # before any TIME_HIGH: no time, dropped
    TH(1),
    TL(10),
    Y(7),
    X(3, 1),  # t = 4096 + 10
    BX(100, 0),
    V12(0b1000_0000_0101),  # x = 100, 102, 111
    V8(0b1000_0001),  # base moved by 12: x = 112, 119
    TRIG(3, 1),
    0xE001,
    0xF123,
    0x7ABC,  # trigger, OTHERS, CONTINUED: no CD events
    TL(20),
    Y(8),
    X(0, 0),  # t = 4116
    TH(2),
    X(5, 1),  # TIME_HIGH resets the low bits: t = 8192
    TL(5),
    BX(340, 1),
    V12(0xFFF),  # x = 340..351, only 340..345 are on the sensor
    TH(1),
    X(6, 0),  # small backward jitter: time stays at 8197
    TH(4095),
    TL(4095),
    X(1, 1),  # t = 2**24 - 1
    TH(0),
    X(2, 1),  # wrap: t = 2**24
]
EVT3_EXPECTED = (
    [(3, 7, 4106, 1)]
    + [(x, 7, 4106, 0) for x in (100, 102, 111, 112, 119)]
    + [(0, 8, 4116, 0), (5, 8, 8192, 1)]
    + [(x, 8, 8197, 1) for x in range(340, 346)]
    + [(6, 8, 8197, 0), (1, 8, 2**24 - 1, 1), (2, 8, 2**24, 1)]
)


def _as_tuples(ev):
    return [tuple(int(v) for v in e) for e in ev[["x", "y", "t", "p"]]]


def _bytes(words, dtype="<u2"):
    return np.array(words, dtype=dtype).tobytes()


def test_evt3_words():
    dec = Evt3Decoder(W3, H3)
    ev = dec.decode(_bytes(EVT3_WORDS))
    dec.finish()
    assert _as_tuples(ev) == EVT3_EXPECTED
    assert dec.dropped_untimed == 1
    tr = dec.trigger_array()
    assert tr.tolist() == [(4106, 3, 1)]


@pytest.mark.parametrize("step", [1, 3, 5, 64])
def test_evt3_chunked_equals_whole(step):
    data = _bytes(EVT3_WORDS)
    dec = Evt3Decoder(W3, H3)
    parts = [dec.decode(data[i : i + step]) for i in range(0, len(data), step)]
    dec.finish()
    assert _as_tuples(np.concatenate(parts)) == EVT3_EXPECTED
    assert len(dec.trigger_array()) == 1


def test_evt2_words():
    def cd(p, lsb, x, y):
        return p << 28 | lsb << 22 | x << 11 | y

    words = [
        cd(1, 3, 9, 9),  # no time yet: dropped
        0x8000_0000 | 10,
        cd(1, 3, 4, 5),  # t = 640 + 3
        0xA000_0000 | 7 << 22 | 2 << 8 | 1,  # trigger id 2 rising at 647
        cd(0, 63, 639, 479),  # t = 640 + 63
        0xE000_0000,
        0xF000_0001,
        0x8000_0000 | (1 << 28) - 1,
        cd(1, 0, 1, 1),  # t = (2**28 - 1) * 64
        0x8000_0000 | 0,
        cd(0, 1, 2, 2),  # wrap: t = 2**34 + 1
    ]
    data = _bytes(words, "<u4")
    for step in (len(data), 3):
        dec = Evt2Decoder(640, 480)
        ev = np.concatenate([dec.decode(data[i : i + step]) for i in range(0, len(data), step)])
        dec.finish()
        assert _as_tuples(ev) == [
            (4, 5, 643, 1),
            (639, 479, 703, 0),
            (1, 1, ((1 << 28) - 1) * 64, 1),
            (2, 2, 2**34 + 1, 0),
        ]
        assert dec.trigger_array().tolist() == [(647, 2, 1)]
        assert dec.dropped_untimed == 1


def _events(t, seed=0, w=640, h=480):
    rng = np.random.default_rng(seed)
    ev = np.empty(len(t), dtype=EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"] = t, rng.integers(0, w, len(t)), rng.integers(0, h, len(t))
    ev["p"] = rng.integers(0, 2, len(t))
    return ev


@pytest.mark.parametrize(
    ("encode", "decode"),
    [(encode_evt3, decode_evt3), (encode_evt2, decode_evt2)],
    ids=["evt3", "evt2"],
)
def test_encode_decode_long_gaps(encode, decode):
    # gaps of 0, 1 µs, 17 s (> one 24-bit wrap), 1 h, and a start far from zero
    base = 1_600_000_000_000_000
    t = base + np.cumsum([0, 0, 1, 5, 17_000_000, 3_600_000_000, 4096, 0, 2**24, 2**34 + 7])
    ev = _events(t)
    np.testing.assert_array_equal(decode(encode(ev, 640, 480)), ev)


def test_evt3_chunk_api_header_and_geometry():
    ev = _events(np.arange(100) * 997 + 5_000_000)
    data = encode_evt3(ev, 640, 480)
    np.testing.assert_array_equal(decode_evt3(data), ev)  # geometry and t0 from the header
    np.testing.assert_array_equal(decode_evt3(data, 640, 480), ev)
    bare = encode_evt3(ev, 640, 480, header=False)
    got = decode_evt3(bare, 640, 480)  # sensor clock: t modulo 2**24
    np.testing.assert_array_equal(got["t"], ev["t"] - (5_000_000 >> 24 << 24))
    # no geometry anywhere: the events' bounds, rounded up to a Prophesee sensor
    np.testing.assert_array_equal(decode_evt3(bare)["x"], got["x"])
    with pytest.raises(EventFormatError, match="not 320x240"):
        decode_evt3(data, 320, 240)
    with pytest.raises(EventFormatError, match="half a 16-bit word"):
        decode_evt3(bare[:-1], 640, 480)
    with pytest.raises(EventFormatError, match="empty"):
        decode_evt3(b"", 640, 480)
    with pytest.raises(EventFormatError, match="says evt2"):
        decode_evt3(encode_evt2(ev, 640, 480))
    with pytest.raises(EventValidationError, match="outside"):
        decode_evt3(bare, 100, 100)
    np.testing.assert_array_equal(decode_evt2(encode_evt2(ev, 640, 480)), ev)


def test_parse_raw_header_variants():
    h, off = parse_raw_header(b"% evt 3.0\n% geometry 1280x720\n\x01\x80")
    assert (h["version"], h["width"], h["height"], off) == ("evt3", 1280, 720, 30)
    h, _ = parse_raw_header(b"% format EVT3;height=720;width=1280\n")
    assert (h["version"], h["width"], h["height"]) == ("evt3", 1280, 720)
    h, _ = parse_raw_header(b"% Width 304\n% Height 240\n% evt 2.0\n")
    assert (h["version"], h["width"], h["height"]) == ("evt2", 304, 240)
    # "% end" closes the header even if the payload starts with '%'
    h, off = parse_raw_header(b"% evt 3.0\n% end\n% evt 2.0\n")
    assert h["version"] == "evt3" and off == 16
    # a payload word whose low byte is 0x25 ('%') and is followed by binary is not header
    h, off = parse_raw_header(b"% evt 3.0\n%\x80\x01\x00\n")
    assert off == 10
    assert parse_raw_header(b"\x00\x80") == ({}, 0)


def test_a_header_t0_that_is_not_a_number_is_ignored():
    """Found by the fuzz run (tests/fuzz): '% t0 e0' crashed the decoder's int()."""
    ev = _events(np.arange(20) * 997 + 5_000)
    bare = encode_evt3(ev, 640, 480, header=False)
    header, _ = parse_raw_header(b"% evt 3.0\n% t0 e0\n% end\n")
    assert "t0" not in header
    got = decode_evt3(b"% evt 3.0\n% geometry 640x480\n% t0 e0\n% end\n" + bare)
    np.testing.assert_array_equal(got["x"], ev["x"])


def _evt21_file(events: np.ndarray, w: int, h: int) -> bytes:
    """EVT 2.1 written word by word from Prophesee's format description, in plain Python (no
    third-party EVT 2.1 codec exists here: faery 0.7.1's panics "not yet implemented"). Events
    of one (time, y, polarity, 32-pixel group) share a mask word."""
    words, high = [], None
    groups: dict = {}
    for e in events:
        groups.setdefault((int(e["t"]), int(e["p"]), int(e["y"]), int(e["x"]) // 32), []).append(
            int(e["x"]) % 32
        )
    for (t, p, y, gx), bits in sorted(groups.items()):
        if t >> 6 != high:
            high = t >> 6
            words.append((0x8 << 60) | ((high & 0x0FFFFFFF) << 32))
        mask = sum(1 << b for b in set(bits))
        words.append((p << 60) | ((t & 0x3F) << 54) | ((gx * 32) << 43) | (y << 32) | mask)
    header = f"% evt 2.1\n% format EVT21;width={w};height={h}\n% end\n".encode()
    return header + np.array(words, dtype="<u8").tobytes()


@pytest.mark.parametrize("seed", [0, 1])
def test_evt21_files(tmp_path, seed):
    """EVT 2.1 (64-bit words, 32-pixel masks; #15): read exactly, as a file (format evt21) and
    as a service body chunk; truncation is an error."""
    from evpr.events.readers import decode_evt21, open_events, read_events
    from evpr.events.readers.evt21 import Evt21Decoder

    rng = np.random.default_rng(seed)
    n = 5000
    t = np.sort(rng.integers(0, 3_000_000, n)) + 10_000_000
    x = (rng.integers(0, 600, n) // 8) * 8 + rng.integers(0, 8, n)  # bursts: masks of several
    ev = make_events(x, rng.integers(0, 480, n), t, rng.integers(0, 2, n))
    key = lambda e: np.lexsort((e["x"], e["y"], e["p"], e["t"]))  # noqa: E731
    ev = ev[key(ev)]
    ev = ev[
        np.concatenate(
            (
                [True],
                np.any(
                    np.diff(np.stack([ev[f].astype(np.int64) for f in "xypt"]), axis=1) != 0, axis=0
                ),
            )
        )
    ]
    path = tmp_path / "f.raw"
    path.write_bytes(_evt21_file(ev, 640, 480))
    stream, fmt = read_events(path)
    assert fmt == "evt21" and (stream.width, stream.height) == (640, 480)
    got = stream.events[key(stream.events)]
    assert len(got) == len(ev)
    for f in ("x", "y", "t", "p"):
        np.testing.assert_array_equal(got[f].astype(np.int64), ev[f].astype(np.int64))
    assert np.all(np.diff(stream.events["t"]) >= 0)
    assert open_events(path).extra.get("geometry_from") == "header"
    body = decode_evt21(path.read_bytes())
    np.testing.assert_array_equal(body["t"], stream.events["t"])
    d = Evt21Decoder(640, 480)
    d.decode(b"\x00" * 12)
    with pytest.raises(EventFormatError, match="64-bit word"):
        d.finish()


@pytest.mark.parametrize("version", ["evt2", "evt21", "evt3"])
def test_a_header_t0_beyond_int64_is_a_format_error(version):
    """A fuzzed header's ``% t0`` of 2**62 us or more was an OverflowError deep in the decoder."""
    from evpr.events.readers.prophesee_raw import decode_raw_chunk, make_decoder

    with pytest.raises(EventFormatError, match="out of range"):
        make_decoder(version, 346, 260, 2**62)
    body = f"% geometry 346x260\n% t0 {10**30}\n% end\n".encode() + bytes(64)
    with pytest.raises(EventFormatError, match="out of range"):
        decode_raw_chunk(version, body)
    assert make_decoder(version, 346, 260, 2**61).t0 == 2**61
