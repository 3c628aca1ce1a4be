"""Several serving processes (``evpr serve --processes N``): what they share, and how.

:mod:`service.supervisor` starts N processes, each listening on the port with its own
``SO_REUSEPORT`` socket; each builds the app from the ``EVPR_*`` environment the CLI sets
(:func:`settings_env`) and loads the models and the index itself. What must be one service
rather than N lives in the **shared directory** (``EVPR_SHARED_DIR``, a private ``mkdtemp``
made by the CLI unless given):

| what | where | how |
|---|---|---|
| the FAISS index | INDEX_DIR | memory-mapped read-only in every process: one copy in the OS page cache |
| metrics | ``prometheus/`` | prometheus-client's multiprocess files (``service.metrics``) |
| sessions | ``sessions.db`` | SQLite (``service.shared_sessions``) |
| viewer uploads | ``recordings/`` | ``.npy`` + ``.json`` (``service.recordings.SharedRecordingStore``) |
| reloads | ``reload.json`` | ``POST /admin/reload`` reloads the process that answers it, then writes the new directories here; the others follow within :data:`FOLLOW_INTERVAL_S` |
"""

from __future__ import annotations

import functools
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import anyio

from evpr.core.atomic import atomic_write_json

log = logging.getLogger(__name__)

RELOAD_FILE = "reload.json"
#: how often a process checks ``reload.json`` for a reload another process did (s)
FOLLOW_INTERVAL_S = 0.25


def make_shared_dir(base: Path | None = None) -> Path:
    """A fresh private directory (mode 0700) with its ``prometheus/`` subdirectory."""
    d = Path(tempfile.mkdtemp(prefix="evpr-serve-", dir=base))
    (d / "prometheus").mkdir()
    return d


def settings_env(settings) -> dict[str, str]:
    """``EVPR_<FIELD>`` variables that rebuild ``settings`` in a worker process (unset fields
    are left out; dicts as JSON, as pydantic-settings reads them)."""
    env = {}
    for name, value in settings.model_dump(mode="json").items():
        if value is None:
            continue
        text = json.dumps(value) if isinstance(value, dict | list) else str(value)
        env[f"EVPR_{name.upper()}"] = text
    return env


def announce_reload(shared_dir: Path, models_dir: Path, index_dir: Path) -> None:
    """Tell the other processes to load ``models_dir`` / ``index_dir`` (atomic write)."""
    note = {
        "generation": time.time_ns(),
        "pid": os.getpid(),
        "models_dir": str(models_dir),
        "index_dir": str(index_dir),
    }
    atomic_write_json(Path(shared_dir) / RELOAD_FILE, note)


def read_reload(shared_dir: Path) -> dict | None:
    try:
        return json.loads((Path(shared_dir) / RELOAD_FILE).read_text())
    except (OSError, ValueError):
        return None


async def follow_reloads(holder, metrics, shared_dir: Path, options: dict) -> None:
    """Reload when another process announced a reload (runs until cancelled). A reload that
    fails here keeps this process's current models and index, as ``/admin/reload`` would."""
    seen = (read_reload(shared_dir) or {}).get("generation", 0)
    while True:
        await anyio.sleep(FOLLOW_INTERVAL_S)
        note = read_reload(shared_dir)
        if not note or note["generation"] <= seen:
            continue
        seen = note["generation"]
        if note["pid"] == os.getpid():
            continue
        models_dir, index_dir = Path(note["models_dir"]), Path(note["index_dir"])
        reload = functools.partial(holder.reload, models_dir, index_dir, **options)
        try:
            new = await anyio.to_thread.run_sync(reload)
        except Exception as exc:  # noqa: BLE001 - keep serving what this process has
            metrics.reloads.labels("refused").inc()
            log.warning("reload announced by process %s refused here: %s", note["pid"], exc)
            continue
        metrics.reloads.labels("ok").inc()
        metrics.loaded(new)
        log.info("followed the reload of process %s to %s", note["pid"], index_dir)


def stores(settings) -> tuple:
    """``(sessions, uploads)``: the stores of this process, or, with a shared directory (several
    processes), the SQLite session store and the upload directory in it; the metrics files of
    processes that died are dropped first (:func:`service.metrics.forget_dead_processes`)."""
    from service.metrics import forget_dead_processes, multiprocess_dir
    from service.recordings import RecordingStore, SharedRecordingStore
    from service.sessions import SessionStore
    from service.shared_sessions import SharedSessionStore

    bounds = (settings.max_sessions, settings.session_history, settings.session_ttl_s)
    if not settings.shared_dir:
        return SessionStore(*bounds), RecordingStore(settings.max_recordings)
    shared = Path(settings.shared_dir)
    if metrics_dir := multiprocess_dir():
        forget_dead_processes(metrics_dir)
    return (
        SharedSessionStore(shared / "sessions.db", *bounds),
        SharedRecordingStore(shared / "recordings", settings.max_recordings),
    )
