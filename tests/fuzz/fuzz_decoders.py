"""Coverage-guided fuzzing (atheris) of every ``POST /localize`` body decoder (#15).

Each input: byte 0 picks the media type (JSON, .npy, packed records, EVT 3.0, EVT 2.0), byte 1
the geometry given in the query (none, 64x48, 640x480, or 1x1), the rest is the body. A
decoder may refuse an input only with :class:`service.decode.DecodeError` (the service's 4xx);
anything else is a crash, and so is an answer that breaks the decoder's promises (events
outside the geometry, unsorted times, more events than the limit).

    .venv/bin/python tests/fuzz/fuzz_decoders.py CORPUS_DIR -max_total_time=60

The seed corpus is ``tests/fuzz/corpus`` (``make_corpus.py`` writes it); run on a copy, as
libFuzzer adds the new inputs it finds to the first directory.
"""

from __future__ import annotations

import sys

import atheris

with atheris.instrument_imports():
    import numpy as np

    from service.decode import CONTENT_TYPES, DecodeError, decode_body

GEOMETRIES = (None, (64, 48), (640, 480), (1, 1))
MAX_EVENTS = 200_000


def one_input(data: bytes) -> None:
    if len(data) < 2:
        return
    kind = CONTENT_TYPES[data[0] % len(CONTENT_TYPES)]
    geo = GEOMETRIES[data[1] % len(GEOMETRIES)]
    w, h = geo if geo else (None, None)
    try:
        stream, _opts = decode_body(kind, data[2:], w, h, MAX_EVENTS)
    except DecodeError as exc:
        assert 400 <= exc.status < 500 and exc.detail, (exc.status, exc.detail)
        return
    ev = stream.events
    assert len(ev) <= MAX_EVENTS
    if len(ev):
        assert int(ev["x"].max()) < stream.width and int(ev["y"].max()) < stream.height
        assert np.all(np.diff(ev["t"]) >= 0)


def main() -> None:
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
