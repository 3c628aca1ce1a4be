"""A training stage's directory: skip a finished one, refuse to clobber an unfinished one."""

from __future__ import annotations

import shutil
from collections.abc import Iterable
from pathlib import Path

from evpr.core.errors import EvprError


def prepare_stage_dir(
    out: Path,
    resume: bool,
    overwrite: bool,
    files: Iterable[str],
    best: str = "best.pt",
    what: str = "run",
    subdirs: Iterable[str] = (),
) -> bool:
    """Make ``out`` ready for a stage; True when a finished one is there (``done.json`` and
    ``best``): nothing is to be done.

    ``overwrite`` (without ``resume``) first deletes ``files``, ``done.json`` and ``subdirs``.
    An unfinished stage (``last.pt`` without ``resume``) and ``resume`` without ``last.pt``
    are :class:`EvprError` naming ``what``.
    """
    if overwrite and not resume:
        for name in (*files, "done.json"):
            (out / name).unlink(missing_ok=True)
        for d in subdirs:
            shutil.rmtree(out / d, ignore_errors=True)
    if (out / "done.json").is_file() and (out / best).is_file() and not resume:
        return True
    if (out / "last.pt").is_file() and not resume:
        raise EvprError(f"{out} holds an unfinished {what}: pass --resume or --overwrite")
    if resume and not (out / "last.pt").is_file():
        raise EvprError(f"--resume: {out / 'last.pt'} does not exist")
    out.mkdir(parents=True, exist_ok=True)
    return False
