"""Atomic writes: every output appears complete or not at all (standard library only).

A file is written into a temporary sibling ``<name>.tmp-<pid>`` (same directory, so same
filesystem) and moved onto its name with ``os.replace``; when the write raises, the temporary
file is removed and the previous file, if any, stays as it was. A directory is built in
``<out>.tmp-<pid>`` and swapped in by :func:`replace_dir`: Linux ``renameat2(RENAME_EXCHANGE)``
exchanges the two in one step, so at every instant ``<out>`` is the old version or the new one.
Where that call is missing two renames are used and the old version waits at
``<out>.old-<pid>`` in between; :func:`cleanup_stale` restores it if the process died there.

The temporary name holds the process id only: two threads of one process must not write the
same path at once.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

log = logging.getLogger(__name__)

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def tmp_sibling(out: Path, tag: str = "tmp", suffix: str = "") -> Path:
    """``<out>.<tag>-<pid><suffix>`` next to ``out`` (same filesystem, so renames are atomic).

    ``suffix`` is for writers that pick the format from the extension (``cv2.imwrite``,
    ``savefig``) or add one of their own (``np.savez``).
    """
    return out.with_name(f"{out.name}.{tag}-{os.getpid()}{suffix}")


@contextlib.contextmanager
def atomic_path(
    path: str | os.PathLike, *, suffix: str = "", parents: bool = False
) -> Iterator[Path]:
    """The temporary sibling (:func:`tmp_sibling`) to write ``path``'s new content in.

    When the block ends normally the temporary file replaces ``path`` (``os.replace``); when it
    raises, the temporary file is removed and ``path`` is left as it was.

    Args:
        path: the file to write.
        suffix: appended to the temporary name (see :func:`tmp_sibling`).
        parents: create ``path``'s missing parent directories first.
    """
    path = Path(path)
    if parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path, suffix=suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike,
    mode: str = "wb",
    *,
    encoding: str | None = None,
    parents: bool = False,
) -> Iterator[IO[Any]]:
    """A file opened with ``mode`` on the temporary sibling of ``path`` (:func:`atomic_path`):
    closed, then moved onto ``path`` when the block ends normally, removed when it raises."""
    with atomic_path(path, parents=parents) as tmp, open(tmp, mode, encoding=encoding) as f:
        yield f


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, parents: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_open(path, "wb", parents=parents) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(
    path: str | os.PathLike, text: str, *, encoding: str | None = None, parents: bool = False
) -> Path:
    """Write ``text`` to ``path`` atomically (``encoding`` as :func:`open`); returns ``path``."""
    with atomic_open(path, "w", encoding=encoding, parents=parents) as f:
        f.write(text)
    return Path(path)


def atomic_write_json(
    path: str | os.PathLike,
    obj: Any,
    *,
    indent: int | None = None,
    newline: bool = False,
    parents: bool = False,
) -> Path:
    """Write ``json.dumps(obj, indent=indent)`` (plus ``"\\n"`` if ``newline``) to ``path``
    atomically, as UTF-8; returns ``path``."""
    text = json.dumps(obj, indent=indent) + ("\n" if newline else "")
    return atomic_write_bytes(path, text.encode("utf-8"), parents=parents)


def pid_alive(pid: int) -> bool:
    """True while process ``pid`` exists (this process included)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)  # signal 0: existence check only
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def cleanup_stale(out: Path) -> None:
    """Remove ``<out>.tmp-<pid>`` left by dead processes; put back an ``<out>.old-<pid>`` that a
    process killed between the two fallback renames of :func:`replace_dir` left without
    ``<out>``."""
    parent = out.parent
    if not parent.is_dir():
        return
    for p in parent.glob(f"{out.name}.*-*"):
        tag, _, pid = p.name[len(out.name) + 1 :].rpartition("-")
        if tag not in ("tmp", "old") or not pid.isdigit() or pid_alive(int(pid)):
            continue
        if tag == "old" and not out.exists():
            log.warning("restoring %s from %s (a writer was killed while swapping)", out, p)
            os.rename(p, out)
        else:
            log.info("removing %s left by an interrupted writer", p)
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
            shutil.rmtree(tmp)  # tmp now holds the old version
        else:
            old = tmp_sibling(out, "old")
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old)
    else:
        os.rename(tmp, out)
    _fsync_dir(out.parent)
