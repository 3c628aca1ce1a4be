"""Atomic replacement of an output directory, and SIGTERM as a clean interruption.

The index is written into a temporary sibling ``<out>.tmp-<pid>`` and only moved to ``<out>``
once complete. Replacing an existing ``<out>`` uses Linux ``renameat2(RENAME_EXCHANGE)``, which
swaps the two directories in one step, so at every instant ``<out>`` is either the old index or
the new one. Where that call is missing, two renames are used and the old index waits at
``<out>.old-<pid>`` in between; :func:`cleanup_stale` restores it if a build died there.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import logging
import os
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


class BuildInterrupted(KeyboardInterrupt):
    """Raised in the main thread when the build receives SIGTERM (the CLI exits 130)."""


def tmp_sibling(out: Path, tag: str = "tmp") -> Path:
    """``<out>.<tag>-<pid>`` next to ``out`` (same filesystem, so renames are atomic)."""
    return out.with_name(f"{out.name}.{tag}-{os.getpid()}")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def cleanup_stale(out: Path) -> None:
    """Remove ``<out>.tmp-<pid>`` left by dead builds; put back an ``<out>.old-<pid>`` that a
    build killed between its two fallback renames left without ``<out>``."""
    parent = out.parent
    if not parent.is_dir():
        return
    for p in parent.glob(f"{out.name}.*-*"):
        tag, _, pid = p.name[len(out.name) + 1 :].rpartition("-")
        if tag not in ("tmp", "old") or not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if tag == "old" and not out.exists():
            log.warning("restoring %s from %s (a build was killed while swapping)", out, p)
            os.rename(p, out)
        else:
            log.info("removing %s left by an interrupted build", p)
            shutil.rmtree(p, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap directories ``a`` and ``b``; False where the kernel/libc cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def fsync_tree(path: Path) -> None:
    """fsync every file of ``path`` and the directory itself (durability before the rename)."""
    for p in path.iterdir():
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    _fsync_dir(path)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def replace_dir(tmp: Path, out: Path) -> None:
    """Move the complete directory ``tmp`` to ``out``, replacing an existing ``out`` atomically."""
    if out.exists():
        if _exchange(tmp, out):
            shutil.rmtree(tmp)  # tmp now holds the old index
        else:
            old = tmp_sibling(out, "old")
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old)
    else:
        os.rename(tmp, out)
    _fsync_dir(out.parent)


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
