"""``evpr.events.types.parse_sensor``: the one parser of a ``WxH`` size (``--sensor``, ``--grid``,
``?sensor=``), accepting every spelling one of its four former copies accepted."""

from __future__ import annotations

import pytest

from evpr.core.errors import EventFormatError, EvprError
from evpr.events.types import MAX_SENSOR_SIDE, parse_sensor


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("346x260", (346, 260)),
        ("346X260", (346, 260)),
        ("346×260", (346, 260)),  # the readers' multiplication sign
        ("346,260", (346, 260)),  # the readers' comma
        (" 346 X 260 ", (346, 260)),
        ("\t640x480\n", (640, 480)),
        ("346 x260", (346, 260)),
        ("+346x+260", (346, 260)),  # the client's int(): a plus sign
        ("3_46x2_60", (346, 260)),  # ... and digit separators
        ("0346x0260", (346, 260)),
        ("\u0663\u0664\u0666x\u0662\u0666\u0660", (346, 260)),  # any decimal digits (the readers)
        ("1x1", (1, 1)),
        (f"{MAX_SENSOR_SIDE}x{MAX_SENSOR_SIDE}", (MAX_SENSOR_SIDE, MAX_SENSOR_SIDE)),
        ((320, 240), (320, 240)),
        ([640, 480], (640, 480)),
        (("640", "480"), (640, 480)),
        (None, None),
    ],
)
def test_parse_sensor(value, expected) -> None:
    assert parse_sensor(value) == expected


@pytest.mark.parametrize(
    "value",
    [
        "",
        " ",
        "big",
        "640",
        "640x",
        "x480",
        "0x480",
        "640x0",
        "-1x480",
        "640x-480",
        f"{MAX_SENSOR_SIDE + 1}x1",
        f"1x{MAX_SENSOR_SIDE + 1}",
        "640x480x3",
        "640*480",
        "640 480",
        "64 0x480",
        "3__46x260",
        "_346x260",
        "346_x260",
        "6.5x4",
        "0x1e3",
        "²x3",
        (1,),
        (640, 480, 3),
        (0, 480),
        ("a", "b"),
        640,
    ],
)
def test_parse_sensor_rejects(value) -> None:
    with pytest.raises(EventFormatError) as exc:
        parse_sensor(value)
    msg = str(exc.value)
    assert msg.startswith(f"invalid sensor geometry {value!r}: expected WIDTHxHEIGHT")
    assert "346x260" in msg


def test_parse_sensor_names_what_it_parsed() -> None:
    with pytest.raises(EvprError, match=r"^invalid grid '3x': expected WIDTHxHEIGHT"):
        parse_sensor("3x", "grid")


def test_the_readers_use_it() -> None:
    from evpr.events import readers

    assert readers.parse_sensor is parse_sensor
