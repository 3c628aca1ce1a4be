"""Atomic replacement of an index directory, and SIGTERM as a clean interruption.

The index is written into a temporary sibling ``<out>.tmp-<pid>`` and only moved to ``<out>``
once complete, by :func:`evpr.core.atomic.replace_dir` (re-exported here with
:func:`~evpr.core.atomic.tmp_sibling`, :func:`~evpr.core.atomic.fsync_tree` and
:func:`~evpr.core.atomic.cleanup_stale`, which restores the old index if a build died while
swapping). :func:`staged_dir` looks ``replace_dir`` up in this module.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from evpr.core.atomic import cleanup_stale, fsync_tree, replace_dir, tmp_sibling

__all__ = [
    "BuildInterrupted",
    "cleanup_stale",
    "fsync_tree",
    "replace_dir",
    "sigterm_raises",
    "staged_dir",
    "tmp_sibling",
]


class BuildInterrupted(KeyboardInterrupt):
    """Raised in the main thread when the build receives SIGTERM (the CLI exits 130)."""


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`BuildInterrupted` so ``finally`` clauses run
    (only in the main thread; elsewhere the block runs unchanged)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise BuildInterrupted(f"received signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def staged_dir(out: Path) -> Iterator[Path]:
    """A fresh temporary sibling of ``out`` (:func:`tmp_sibling`) to write its next version in.

    When the block ends normally the directory is fsynced and swapped in (:func:`replace_dir`);
    when it raises, SIGTERM included (:func:`sigterm_raises`), it is removed and ``out`` stays
    as it was. A SIGKILL leaves it behind for :func:`cleanup_stale`.
    """
    tmp = tmp_sibling(out)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        with sigterm_raises():
            yield tmp
            fsync_tree(tmp)
            replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
