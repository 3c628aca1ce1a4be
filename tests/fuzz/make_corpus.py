"""Write the seed corpus of ``fuzz_decoders.py``: one small valid body per media type and
geometry byte, prefixed as the fuzzer reads them. ``python tests/fuzz/make_corpus.py``."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from evpr.events.readers import encode_evt2, encode_evt3
from evpr.events.types import EVENT_DTYPE, make_events
from service.decode import CONTENT_TYPES

OUT = Path(__file__).resolve().parent / "corpus"


def main() -> None:
    rng = np.random.default_rng(0)
    n = 40
    ev = make_events(
        rng.integers(0, 64, n), rng.integers(0, 48, n), np.sort(rng.integers(0, 30_000, n)),
        rng.integers(0, 2, n),
    )  # fmt: skip
    npy = io.BytesIO()
    np.save(npy, ev)
    doc = {
        "sensor": {"width": 64, "height": 48},
        "events": {k: ev[k].tolist() for k in ("x", "y", "t", "p")},
        "top_k": 3,
    }
    bodies = {
        "application/json": json.dumps(doc).encode(),
        "application/x-npy": npy.getvalue(),
        "application/octet-stream": np.ascontiguousarray(ev, EVENT_DTYPE).tobytes(),
        "application/x-evt3": encode_evt3(ev, 64, 48),
        "application/x-evt2": encode_evt2(ev, 64, 48),
    }
    OUT.mkdir(exist_ok=True)
    for kind, body in bodies.items():
        k = CONTENT_TYPES.index(kind)
        for g in (0, 1):
            name = kind.rsplit("/", 1)[1] + f"-geo{g}"
            (OUT / name).write_bytes(bytes([k, g]) + body)
    headerless = encode_evt3(ev, 64, 48, header=False)
    (OUT / "x-evt3-bare").write_bytes(
        bytes([CONTENT_TYPES.index("application/x-evt3"), 0]) + headerless
    )


if __name__ == "__main__":
    main()
