"""``evpr index info INDEX_DIR``: a summary of an index (from its manifest; nothing is hashed)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from evpr.core.errors import IndexDirError
from evpr.runtime.index_store import EdgeLayout, data_files, read_manifest


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def info(index_dir: str | os.PathLike) -> dict[str, Any]:
    """The summary as a dict (count, factory, dims, sizes, bytes per image, edge maps, models,
    source)."""
    index_dir = Path(index_dir)
    m = read_manifest(index_dir)
    files = data_files(m)
    sizes = {n: (index_dir / n).stat().st_size for n in files if (index_dir / n).is_file()}
    count = int(m["count"])
    models = m.get("models") or {}
    mj = models.get("model_json") or {}
    return {
        "index_dir": str(index_dir),
        "index_id": m.get("index_id"),
        "count": count,
        "factory": m["factory"],
        "search_params": m.get("search_params", ""),
        "retrieval_dim": m["retrieval_dim"],
        "cls_dim": m["cls_dim"],
        "edges": _edges(m, index_dir),
        "sizes": sizes,
        "index_bytes_per_image": sizes.get("index.faiss", 0) / max(count, 1),
        "total_bytes_per_image": sum(sizes.values()) / max(count, 1),
        "models_dir": models.get("dir"),
        "preset": mj.get("preset"),
        "quantized": mj.get("quantized"),
        "model_files": models.get("files", {}),
        "source": m.get("source", {}),
        "skipped": (m.get("skipped") or {}).get("count", 0),
        "created": m.get("created"),
        "version": m.get("version", 1),
        "parent": m.get("parent"),
        "updates": m.get("updates") or [],
        "evpr_version": m.get("evpr_version"),
        "embedding": (m.get("build") or {}).get("embedding", {}),
    }


def _edges(m: dict[str, Any], index_dir: Path) -> dict[str, Any] | None:
    """The manifest's ``edges`` block as :class:`EdgeLayout` reads it (None: no edge maps;
    ``{"error": ...}``: a block that does not parse)."""
    if "edges" not in m:
        return None
    try:
        lay = EdgeLayout.from_manifest(m["edges"], index_dir)
    except IndexDirError as exc:
        return {"error": str(exc)}
    return lay.to_manifest()


def _edges_line(edges: dict[str, Any] | None) -> str:
    if edges is None:
        return "none (built before the edge check: no edge check; rebuild to get them)"
    if "error" in edges:
        return f"unreadable: {edges['error']}"
    fw, fh = edges["frame_grid"]
    return f"{edges['width']} x {edges['height']} (of the {fw} x {fh} event frame grid)"


def format_info(d: dict[str, Any]) -> str:
    """The summary as aligned text lines."""
    src = d["source"]
    if src.get("kind") == "dataset":
        where = f"dataset {src.get('dataset')} traverse {src.get('traverse')} split {src.get('split')} ({src.get('images')})"
    else:
        where = f"csv {src.get('csv')}"
    lines = [
        ("index", f"{d['index_dir']} (id {d['index_id']})"),
        ("images", f"{d['count']} ({d['skipped']} skipped)"),
        (
            "factory",
            f"{d['factory']}" + (f"  search {d['search_params']}" if d["search_params"] else ""),
        ),
        ("dims", f"retrieval {d['retrieval_dim']}, classification {d['cls_dim']} (float16)"),
        ("edge maps", _edges_line(d.get("edges"))),
        ("files", ", ".join(f"{n} {_size(s)}" for n, s in d["sizes"].items())),
        (
            "per image",
            f"index {_size(d['index_bytes_per_image'])}, all files {_size(d['total_bytes_per_image'])}",
        ),
        ("models", f"{d['models_dir']} (preset {d['preset']}, int8 {bool(d['quantized'])})"),
    ]
    lines += [(f"  {n}", sha[:16]) for n, sha in sorted(d["model_files"].items())]
    lines += [("source", where), ("created", f"{d['created']} by evpr {d['evpr_version']}")]
    if d.get("version", 1) > 1:
        last = d["updates"][-1] if d.get("updates") else {}
        lines.append(
            (
                "version",
                f"{d['version']} (parent {d.get('parent')}; last update: {last.get('op')} "
                f"{last.get('images')} images at {last.get('at')})",
            )
        )
    emb = d.get("embedding") or {}
    if emb.get("images"):
        lines.append(("embedding", f"{emb['images']} images, {emb.get('images_per_s')} images/s"))
    width = max(len(k) for k, _ in lines)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in lines)
