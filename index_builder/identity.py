"""What an index was built from, and whether an existing one still fits: the models' identity
(``model.json`` and the hash of every file it lists), the edge-check parameters, and the key
that says which shards of a work directory can be reused (:mod:`index_builder.build`)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from evpr.core.errors import EvprError, IndexDirError, ModelError
from evpr.events.edges import EdgeConfig
from evpr.runtime.index_store import EdgeLayout, read_manifest, sha256_file

log = logging.getLogger(__name__)


def model_identity(models: Path) -> dict[str, Any]:
    """model.json, its sha256 and the sha256 of each model file it lists (hashed here)."""
    path = models / "model.json"
    try:
        model_json = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"{path}: missing (not a MODEL_DIR written by 'evpr export')") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}: unreadable JSON ({exc})") from None
    listed = model_json.get("files") or {}
    if "image_branch.onnx" not in listed:
        raise ModelError(f"{path}: 'files' does not list image_branch.onnx")
    files = {}
    for name, recorded in sorted(listed.items()):
        f = models / name
        if not f.is_file():
            raise ModelError(f"{f}: missing (listed in {path})")
        files[name] = sha256_file(f)
        if recorded and files[name] != recorded:
            raise ModelError(f"{f}: sha256 differs from {path} (modified after export?)")
    return {
        "dir": str(models),
        "model_json": model_json,
        "model_json_sha256": sha256_file(path),
        "files": files,
    }


def edge_config(model_json: dict[str, Any]) -> dict[str, Any] | None:
    """The edge-check parameters ``model.json`` gives (as ``ModelBundle.edge_config``, as a
    dict), or None when its ``edge_check`` is invalid (loading the models says why)."""
    d = model_json.get("edge_check")
    try:
        return (EdgeConfig.from_dict(d) if isinstance(d, dict) else EdgeConfig()).to_dict()
    except (EvprError, TypeError):
        return None


def up_to_date(
    out: Path, ident: dict, source: dict, factory: str, search_params: str | None = None
) -> bool:
    """True when ``out`` is an index of these images, models and factory; raises when it is
    something else (so that nothing is replaced without ``--overwrite``)."""
    try:
        m = read_manifest(out)
    except IndexDirError as exc:
        raise IndexDirError(
            f"{out} exists and is not a valid index ({exc}); pass --overwrite"
        ) from None
    diffs = []
    if (m.get("models") or {}).get("files") != ident["files"]:
        diffs.append("models")
    if (m.get("source") or {}).get("fingerprint") != source["fingerprint"]:
        diffs.append("images")
    if m.get("factory") != factory:
        diffs.append(f"factory ({m.get('factory')!r})")
    if search_params is not None and m.get("search_params") != search_params:
        diffs.append(f"search parameters ({m.get('search_params')!r})")
    if "edges" not in m:
        log.warning(
            "%s has no edge maps (built before the edge check): the edge check is unavailable "
            "for it; pass --overwrite to rebuild it with them",
            out,
        )
    elif (m["edges"] or {}).get("config") != edge_config(ident["model_json"]):
        diffs.append("edge-check parameters")
    if diffs:
        raise IndexDirError(
            f"{out} exists, built with different {', '.join(diffs)}; pass --overwrite to rebuild"
        )
    return True


def work_key(
    ident: dict[str, Any],
    bundle: Any,
    precision: str,
    source: dict[str, Any],
    shard_size: int,
    edges: EdgeLayout,
) -> dict[str, Any]:
    """What the shards of a work directory are valid for: the models, the runtime, the images,
    the shard size and the edge maps' layout."""
    return {
        "models": ident["files"],
        "precision": getattr(bundle, "precision", precision),
        "backend": getattr(bundle, "backend", "onnxruntime"),
        "source": source["fingerprint"],
        "shard_size": shard_size,
        "edges": edges.to_manifest(),  # model.json's edge_check is not in the graphs' hashes
    }
