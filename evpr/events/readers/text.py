"""Text files, one event a line: ``t x y p`` (the Event Camera Dataset layout, Mueggler 2017).

``t`` is in seconds (converted to µs, rounded to the nearest µs: exact for timestamps given
with up to 6 decimals below ~4e9 s), ``x`` and ``y`` are pixels, ``p`` is 0/1 (or -1/1).
Whitespace-separated; lines starting with ``#`` are comments. The file carries no sensor
geometry: pass ``sensor``. It is parsed in blocks of :data:`BLOCK_BYTES`, so it streams.
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evpr.core.errors import EventFormatError
from evpr.events.readers._common import Sensor, Source, columns_to_events, resolve_geometry

BLOCK_BYTES = 16 << 20
_ROW_DTYPE = np.dtype([("t", "f8"), ("x", "i4"), ("y", "i4"), ("p", "i1")])
_NUMBER = re.compile(rb"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def looks_like_text(head: bytes) -> bool:
    """True if the first non-comment line of ``head`` is four numbers."""
    try:
        head.decode("ascii")
    except UnicodeDecodeError:
        # a block boundary may split nothing in ASCII; any non-ASCII byte means binary
        return False
    for line in head.splitlines()[:50]:
        line = line.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        return len(parts) == 4 and all(_NUMBER.match(p) for p in parts)
    return False


def _parse(block: bytes, path: Path, first_line: int) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # a block of comments only
            rows = np.loadtxt(io.BytesIO(block), dtype=_ROW_DTYPE, comments="#", ndmin=1)
    except ValueError as exc:
        msg = str(exc).split("; use `usecols`")[0].rstrip(".")
        msg = re.sub(r"at row (\d+)", lambda m: f"near line {first_line + int(m.group(1))}", msg)
        raise EventFormatError(
            f"{path}: not an event text file 't[s] x y p' ({msg}; truncated or garbage?)"
        ) from None
    return columns_to_events({k: rows[k] for k in ("x", "y", "t", "p")}, path)


def open_text(path: Path, sensor: Sensor | None = None) -> Source:
    """Open a ``t x y p`` text file; its geometry comes from ``sensor``, else from the bounds of
    its first block's events (with a warning)."""
    with path.open("rb") as f:
        head = f.read(4096)
    if not looks_like_text(head):
        raise EventFormatError(
            f"{path}: not an event text file: the first line is not four numbers 't[s] x y p'"
        )

    def first_block() -> np.ndarray:
        with path.open("rb") as f:
            data = f.read(BLOCK_BYTES)
        cut = data.rfind(b"\n") + 1 if len(data) == BLOCK_BYTES else len(data)
        return _parse(data[:cut], path, 1)

    width, height = resolve_geometry(path, "text", None, sensor, first_block)

    def chunks() -> Iterator[np.ndarray]:
        line = 1
        rest = b""
        with path.open("rb") as f:
            while True:
                data = f.read(BLOCK_BYTES)
                if not data:
                    break
                data = rest + data
                cut = data.rfind(b"\n") + 1
                if cut == 0:
                    rest = data
                    continue
                block, rest = data[:cut], data[cut:]
                yield _parse(block, path, line)
                line += block.count(b"\n")
        if rest.strip():
            yield _parse(rest, path, line)

    return Source("text", width, height, chunks())
