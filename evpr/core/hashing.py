"""sha256 helpers for model and index directories (stdlib only).

Every artifact directory (``MODEL_DIR``, ``INDEX_DIR``) records the sha256 of its files in its
JSON manifest; these helpers compute and check them.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

_CHUNK = 1 << 20  # 1 MiB


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path, chunk_size: int = _CHUNK) -> str:
    """Hex sha256 of a file's content, read in ``chunk_size`` byte chunks (constant memory).

    Raises:
        FileNotFoundError / OSError: the file cannot be read.
    """
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        while block := f.read(chunk_size):
            h.update(block)
    return h.hexdigest()


def sha256_json(obj: Any) -> str:
    """sha256 of a JSON-serialisable object in canonical form (sorted keys, no spaces)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return sha256_bytes(text.encode("utf-8"))


def check_files(root: str | Path, expected: Mapping[str, str]) -> dict[str, str]:
    """Compare files under ``root`` against their expected sha256.

    Args:
        root: the directory the names are relative to.
        expected: ``{relative name: hex sha256}``.

    Returns:
        ``{name: problem}`` for every file that is missing, unreadable or whose sha256 differs
        (``"missing"``, ``"unreadable: ..."``, ``"sha256 <actual> != <expected>"``); empty when
        all match.
    """
    root = Path(root)
    problems: dict[str, str] = {}
    for name, want in expected.items():
        path = root / name
        if not path.is_file():
            problems[name] = "missing"
            continue
        try:
            got = sha256_file(path)
        except OSError as exc:
            problems[name] = f"unreadable: {exc}"
            continue
        if got != want:
            problems[name] = f"sha256 {got[:12]}... != expected {str(want)[:12]}..."
    return problems
