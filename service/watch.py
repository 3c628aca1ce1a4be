"""Picking up a new version of the index by itself (``EVPR_WATCH_INDEX_S``).

``evpr index add/remove`` (and ``evpr index build --overwrite``) swap a new version into
INDEX_DIR atomically. With a watch interval set, the service checks INDEX_DIR's
``manifest.json`` that often and, when its ``index_id`` differs from the served index's,
reloads the same models and index directory as ``POST /admin/reload`` would: the new version is
loaded completely, then swapped in between requests; a version that fails to load is logged and
the old one keeps serving (retried when the manifest changes again).
"""

from __future__ import annotations

import functools
import json
import logging
from pathlib import Path

import anyio

log = logging.getLogger(__name__)


def manifest_id(index_dir: Path) -> str | None:
    """INDEX_DIR's current ``index_id``; None while it cannot be read (mid-swap, removed)."""
    try:
        return json.loads((Path(index_dir) / "manifest.json").read_text()).get("index_id")
    except (OSError, ValueError):
        return None


async def watch_index(holder, metrics, interval_s: float, options: dict) -> None:
    """Reload whenever the served index directory holds another version (runs until cancelled)."""
    refused: str | None = None
    while True:
        await anyio.sleep(interval_s)
        cur = holder.get()
        if cur is None:
            continue
        served = cur.index_info()["id"]
        on_disk = await anyio.to_thread.run_sync(manifest_id, cur.index_dir)
        if on_disk is None or on_disk in (served, refused):
            continue
        try:
            reload = functools.partial(holder.reload, cur.models_dir, cur.index_dir, **options)
            new = await anyio.to_thread.run_sync(reload)
        except Exception as exc:  # noqa: BLE001 - keep serving the old version
            refused = on_disk
            metrics.reloads.labels("refused").inc()
            log.warning("index %s changed to %s but does not load: %s", cur.index_dir, on_disk, exc)
            continue
        refused = None
        metrics.reloads.labels("ok").inc()
        metrics.loaded(new)
        log.info("index %s: version %s swapped in (was %s)", cur.index_dir, on_disk, served)
