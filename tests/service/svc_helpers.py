"""Helpers of the service and client tests: encodings of an event window, and an independent
in-process reference of the ranking (ModelBundle + IndexStore, not ``service.pipeline``)."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np

from evpr.events.frame import event_frame
from evpr.events.geometry import map_to_grid
from evpr.events.readers import encode_evt2, encode_evt3
from evpr.events.types import EVENT_DTYPE, EventStream

OCTET = "application/octet-stream"


def npy_bytes(events: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, events, allow_pickle=False)
    return buf.getvalue()


def json_body(stream: EventStream, **options) -> dict:
    ev = stream.events
    return {
        "sensor": {"width": stream.width, "height": stream.height},
        "events": {k: ev[k].tolist() for k in ("x", "y", "t", "p")},
        **options,
    }


KINDS = (
    "json",
    "x-npy",
    "octet-stream",
    "x-evt3+header",
    "x-evt3",
    "x-evt2+header",
    "x-evt2",
)


def encode(stream: EventStream, kind: str) -> dict:
    """``httpx`` request arguments sending ``stream`` as ``kind`` (one of :data:`KINDS`)."""
    ev, w, h = stream.events, stream.width, stream.height
    geo = {"width": w, "height": h}
    if kind == "json":
        return {"json": json_body(stream)}
    if kind == "x-npy":
        content = npy_bytes(ev)
    elif kind == "octet-stream":
        content = np.ascontiguousarray(ev, EVENT_DTYPE).tobytes()
    else:
        encoder = encode_evt3 if kind.startswith("x-evt3") else encode_evt2
        header = kind.endswith("+header")
        content = encoder(ev, w, h, header=header)
        if header:
            geo = {}
        kind = kind.removesuffix("+header")
    return {"content": content, "params": geo, "headers": {"content-type": f"application/{kind}"}}


def octet(stream: EventStream, **params) -> dict:
    """Request arguments of one packed-records request with query ``params``."""
    return {
        "content": np.ascontiguousarray(stream.events, EVENT_DTYPE).tobytes(),
        "params": {"width": stream.width, "height": stream.height, **params},
        "headers": {"content-type": OCTET},
    }


def reference_frame(res, stream: EventStream, t_end_us: int | None = None) -> np.ndarray:
    """The event frame of the model's window ending at ``t_end_us`` (default: last event)."""
    fw, fh = res.frame_grid
    ev = stream.events
    if (stream.width, stream.height) != (fw, fh):
        ev = map_to_grid(ev, stream.width, stream.height, fw, fh)
    t_end = int(stream.events["t"][-1]) if t_end_us is None else t_end_us
    return event_frame(ev, fw, fh, config=res.frame_config, t_end_us=t_end)


def served_depth(res) -> int:
    """The re-ranking depth the service uses by default with these resources."""
    from service.app import default_rerank_depth
    from service.settings import Settings

    return default_rerank_depth(Settings(), res)


def served_distance_weight(res) -> float:
    """The fused-score weight the service re-ranks with by default with these resources."""
    from service.app import rerank_distance_weight
    from service.settings import Settings

    return rerank_distance_weight(Settings(), res)


def served_edge_weight(res) -> float:
    """The edge check's weight the service re-ranks with by default with these resources."""
    from service.app import rerank_edge_weight
    from service.settings import Settings

    return rerank_edge_weight(Settings(), res)


def reference_ranking(
    res,
    stream: EventStream,
    top_k: int,
    depth: int,
    rerank: bool = True,
    t_end_us: int | None = None,
    distance_weight: float | None = None,
    edge_weight: float | None = None,
) -> tuple[list[str], np.ndarray]:
    """(image ids best first, scores or distances) computed in-process from the runtime API.

    Re-ranked candidates are ordered by ``logit - distance_weight * (squared distance +
    edge_weight * edge cost)`` (:func:`evpr.core.scoring.rerank_order`), by default with the
    service's default weights."""
    from evpr.core.scoring import rerank_order
    from evpr.events.edges import edge_costs, frame_edges

    frame = reference_frame(res, stream, t_end_us)
    retr, cls = res.models.embed_event_frames(frame[None])
    k = min(max(top_k, depth) if rerank else top_k, len(res.index))
    dist, ids = res.index.search(retr, k)
    dist, ids = dist[0], ids[0]
    values = dist
    if rerank:
        w = served_distance_weight(res) if distance_weight is None else distance_weight
        logits = res.models.rerank(cls[0], res.index.cls_features(ids)).astype(np.float64)
        e = served_edge_weight(res) if edge_weight is None else edge_weight
        edge = None
        if e and w:
            cfg = res.models.edge_config
            edge = edge_costs(frame_edges(frame, cfg), res.index.edges(ids), cfg)
        order = rerank_order(logits, dist, w, edge, e)
        ids, values = ids[order], 1.0 / (1.0 + np.exp(-logits[order]))
    meta = res.index.metadata(ids[:top_k])
    return [str(m["id"]) for m in meta], values[:top_k]


def mismatched_copy(index_dir: Path, out: Path) -> Path:
    """A copy of ``index_dir`` whose manifest says it was built with other models."""
    shutil.copytree(index_dir, out)
    path = out / "manifest.json"
    manifest = json.loads(path.read_text())
    models = manifest.setdefault("models", {})
    files = models.get("files") or {}
    models["files"] = {name: "0" * 64 for name in files} or {"event_branch.onnx": "0" * 64}
    if isinstance(models.get("identity"), dict) and "files" in models["identity"]:
        models["identity"]["files"] = dict(models["files"])
    path.write_text(json.dumps(manifest, indent=1))
    return out


def tiny_observation(t: float):
    """A two-candidate shortlist at ``t`` seconds, for the session stores' tests."""
    from evpr.sequence import Observation

    return Observation(t, np.array([1, 2]), np.zeros((2, 2)), np.array([0.1, 0.2]))


class FakeClock:
    """A clock the test moves by hand (``clock.t += 10``)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def edgeless_copy(index_dir: Path, out: Path) -> Path:
    """A copy of ``index_dir`` as an index built before the edge maps (no edges file, block
    or checksum)."""
    from evpr.runtime.index_store import EDGES_FILE

    shutil.copytree(index_dir, out)
    (out / EDGES_FILE).unlink()
    path = out / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest.pop("edges")
    for key in ("checksums", "sizes"):
        manifest.get(key, {}).pop(EDGES_FILE, None)
    path.write_text(json.dumps(manifest))
    return out
