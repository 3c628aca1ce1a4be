"""The ``sensor`` query parameter of ``POST /recordings``: the shared size parser, a 422 when
bad, None when absent or empty."""

from __future__ import annotations

import pytest
from fastapi import HTTPException

from service.sources_api import _sensor


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (None, None),
        ("", None),
        ("346x260", (346, 260)),
        ("346X260", (346, 260)),
        ("346×260", (346, 260)),
        (" 346 , 260 ", (346, 260)),
    ],
)
def test_sensor(value: str | None, expected: tuple[int, int] | None) -> None:
    assert _sensor(value) == expected


@pytest.mark.parametrize("value", ["big", "0x260", "65536x1", "346x", "²x3"])
def test_bad_sensor_is_a_422_naming_it(value: str) -> None:
    with pytest.raises(HTTPException) as exc:
        _sensor(value)
    assert exc.value.status_code == 422
    assert "WIDTHxHEIGHT" in exc.value.detail and repr(value) in exc.value.detail
