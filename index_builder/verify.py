"""``evpr index verify INDEX_DIR [--models MODEL_DIR]``: is this index intact, and was it built
with exactly these models?

Checks: every file present; sha256 of each data file (the edge maps too, where the index has
them) equals the manifest's; the FAISS index, the features, the edge maps and the metadata hold
``count`` rows of the recorded dimensions; metadata rows are finite coordinates; with
``--models``, the sha256 of model.json and of every model file equal those the index was built
with, and the dimensions agree.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from evpr.core.errors import EvprError, IndexDirError
from evpr.runtime.index_store import IndexStore, checksum_problems, read_manifest, sha256_file

log = logging.getLogger(__name__)


def model_problems(manifest: dict, models: Path) -> list[str]:
    """Differences between MODEL_DIR ``models`` and the models recorded in ``manifest``."""
    built = manifest.get("models") or {}
    problems = []
    mj_path = models / "model.json"
    if not mj_path.is_file():
        return [f"{mj_path} is missing"]
    if built.get("model_json_sha256") and sha256_file(mj_path) != built["model_json_sha256"]:
        problems.append(f"{mj_path} differs from the model.json the index was built with")
    for name, sha in sorted((built.get("files") or {}).items()):
        f = models / name
        if not f.is_file():
            problems.append(f"{f} is missing")
        elif sha256_file(f) != sha:
            problems.append(f"{f} sha256 differs from the one the index was built with")
    try:
        mj = json.loads(mj_path.read_text())
    except (OSError, ValueError) as exc:
        return [*problems, f"{mj_path}: unreadable JSON ({exc})"]
    for key in ("retrieval_dim", "cls_dim"):
        if mj.get(key) is not None and int(mj[key]) != int(manifest[key]):
            problems.append(f"{mj_path}: {key} {mj[key]}, index has {manifest[key]}")
    return problems


def verify(index_dir: str | os.PathLike, models: str | os.PathLike | None = None) -> list[str]:
    """All problems found (empty list: the index is intact and, if given, matches ``models``)."""
    index_dir = Path(index_dir)
    try:
        manifest = read_manifest(index_dir)
    except IndexDirError as exc:
        return [str(exc)]
    problems = checksum_problems(index_dir, manifest)
    if not problems:  # the structural checks need readable files
        try:
            store = IndexStore.load(index_dir)
        except EvprError as exc:
            problems.append(str(exc))
        else:
            loc = store.locations()
            if not np.isfinite(loc).all():
                problems.append(f"{index_dir}: metadata has non-finite coordinates")
            store.close()
    if models is not None:
        problems += model_problems(manifest, Path(models))
    return problems


def main(index_dir: str | os.PathLike, models: str | os.PathLike | None = None) -> Path:
    """Verify ``index_dir``; raises :class:`IndexDirError` naming every problem found."""
    problems = verify(index_dir, models)
    if problems:
        raise IndexDirError(f"{index_dir}: verification failed: " + "; ".join(problems))
    log.info("%s: OK", index_dir)
    return Path(index_dir)
