"""The ASCII ``%`` header of Prophesee RAW files (EVT 2.0 / EVT 3.0).

A RAW file starts with lines that begin with ``%`` (``% key value``), optionally closed by
``% end``; the binary payload follows the last header line. The header may say which encoding
follows (``% evt 3.0`` or ``% format EVT3;width=1280;height=720``) and the sensor geometry
(``% geometry 1280x720``, the ``format`` line, or ``% Width`` / ``% Height``). Older files
(e.g. Prophesee's Gen3 samples) carry no geometry at all: the caller must then be told it.
"""

from __future__ import annotations

import re

# A header line longer than this, or one holding control bytes, is payload, not header.
_MAX_LINE = 4096
_PRINTABLE = re.compile(rb"^[\x20-\x7e\t\r]*$")


def _version(word: str) -> str | None:
    w = word.strip().lower().removeprefix("evt").strip()
    return {"2": "evt2", "2.0": "evt2", "2.1": "evt21", "3": "evt3", "3.0": "evt3"}.get(w)


def parse_raw_header(data: bytes) -> tuple[dict, int]:
    """Parse the ``%`` header at the start of ``data``.

    Args:
        data: the first bytes of a RAW file or chunk (the whole header must be inside; 64 KiB is
            plenty). Data without a header gives an empty header and offset 0.

    Returns:
        ``(header, payload_offset)``: ``header`` maps the raw keys (lower-cased) to their values
        and adds the parsed entries ``"version"`` (``"evt2"``, ``"evt21"``, ``"evt3"``) and
        ``"width"``, ``"height"`` (ints) when the header gives them, ``"t0"`` (µs, faery's
        ``% t0`` extension) when present; ``payload_offset`` is the byte offset of the payload.
    """
    header: dict = {}
    pos = 0
    n = len(data)
    while pos < n and data[pos : pos + 1] == b"%":
        end = data.find(b"\n", pos, pos + _MAX_LINE)
        if end < 0:
            if n - pos < _MAX_LINE and _PRINTABLE.match(data[pos:]):
                end = n - 1  # header-only data without a final newline
            else:
                break
        line = data[pos : end + 1]
        if not _PRINTABLE.match(line.rstrip(b"\n")):
            break  # a payload word that happens to start with 0x25
        pos = end + 1
        text = line[1:].decode("ascii").strip()
        if text.lower() == "end":
            break
        key, _, value = text.partition(" ")
        key = key.strip().lower()
        value = value.strip()
        if not key:
            continue
        header[key] = value
        _interpret(header, key, value)
    return header, pos


def _interpret(header: dict, key: str, value: str) -> None:
    if key == "evt":
        v = _version(value)
        if v:
            header["version"] = v
    elif key == "format":
        parts = [p.strip() for p in value.split(";")]
        v = _version(parts[0])
        if v:
            header["version"] = v
        fields = dict(p.split("=", 1) for p in parts[1:] if "=" in p)
        if fields.get("width", "").isdigit() and fields.get("height", "").isdigit():
            header["width"], header["height"] = int(fields["width"]), int(fields["height"])
    elif key == "geometry":
        m = re.fullmatch(r"(\d+)\s*x\s*(\d+)", value)
        if m:
            header["width"], header["height"] = int(m.group(1)), int(m.group(2))
    elif key in ("width", "height") and value.isdigit():
        header[key] = int(value)
    elif key == "t0":  # faery's extension; anything but a number is ignored (t0 = 0)
        if value.isdigit():
            header["t0"] = int(value)
        else:
            header.pop("t0", None)


def header_geometry(header: dict) -> tuple[int, int] | None:
    """``(width, height)`` from a parsed header, or None when it does not say."""
    w, h = header.get("width"), header.get("height")
    if isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0:
        return w, h
    return None
