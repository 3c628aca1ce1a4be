"""``evpr localize --sensor``: the shared size parser, as an argparse error when bad."""

from __future__ import annotations

import argparse

import pytest

from evpr.client.cli import _sensor


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("346x260", (346, 260)),
        ("346X260", (346, 260)),
        ("346×260", (346, 260)),
        (" +346 x 260", (346, 260)),
    ],
)
def test_sensor(text: str, expected: tuple[int, int]) -> None:
    assert _sensor(text) == expected


@pytest.mark.parametrize("text", ["big", "0x260", "346x260x1", "-1x5"])
def test_bad_sensor_is_an_argparse_error_naming_it(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="WIDTHxHEIGHT") as exc:
        _sensor(text)
    assert repr(text) in str(exc.value)
