"""``evpr.core.atomic``: a file or directory appears complete or not at all, and a write that
raises leaves the previous version and no temporary behind."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from evpr.core import atomic as A


class Boom(Exception):
    """Raised by a test writer midway through its write."""


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_tmp_sibling_names_the_process() -> None:
    out = Path("/x/out.json")
    assert A.tmp_sibling(out) == Path(f"/x/out.json.tmp-{os.getpid()}")
    assert A.tmp_sibling(out, "old") == Path(f"/x/out.json.old-{os.getpid()}")
    assert A.tmp_sibling(out, suffix=".png") == Path(f"/x/out.json.tmp-{os.getpid()}.png")


def test_writes_give_the_content_and_leave_nothing_else(tmp_path: Path) -> None:
    assert A.atomic_write_bytes(tmp_path / "b", b"\x00\x01") == tmp_path / "b"
    assert A.atomic_write_text(tmp_path / "t", "héllo\n", encoding="utf-8") == tmp_path / "t"
    assert A.atomic_write_json(tmp_path / "j", {"a": [1, 2]}) == tmp_path / "j"
    A.atomic_write_json(tmp_path / "k", {"a": 1}, indent=2, newline=True)
    assert (tmp_path / "b").read_bytes() == b"\x00\x01"
    assert (tmp_path / "t").read_text(encoding="utf-8") == "héllo\n"
    assert (tmp_path / "j").read_text() == json.dumps({"a": [1, 2]})
    assert (tmp_path / "k").read_text() == json.dumps({"a": 1}, indent=2) + "\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "j", "k", "t"]


def test_a_write_replaces_the_old_file(tmp_path: Path) -> None:
    out = tmp_path / "out.txt"
    out.write_text("old")
    A.atomic_write_text(out, "new")
    assert out.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_parents_are_created_on_request(tmp_path: Path) -> None:
    out = tmp_path / "a" / "b" / "out.bin"
    with pytest.raises(FileNotFoundError):
        A.atomic_write_bytes(out, b"x")
    A.atomic_write_bytes(out, b"x", parents=True)
    assert out.read_bytes() == b"x"


@pytest.mark.parametrize("existing", [True, False], ids=["replacing", "new"])
def test_a_write_raising_midway_leaves_the_old_file_and_no_temporary(
    tmp_path: Path, existing: bool
) -> None:
    out = tmp_path / "out.bin"
    if existing:
        out.write_bytes(b"old content")
    with pytest.raises(Boom), A.atomic_open(out) as f:
        f.write(b"half of the new")
        raise Boom
    assert sorted(p.name for p in tmp_path.iterdir()) == (["out.bin"] if existing else [])
    if existing:
        assert out.read_bytes() == b"old content"


def test_a_path_writer_raising_midway_leaves_the_old_file_and_no_temporary(
    tmp_path: Path,
) -> None:
    out = tmp_path / "plot.png"
    out.write_bytes(b"old")
    with pytest.raises(Boom), A.atomic_path(out, suffix=".png") as tmp:
        assert tmp.parent == out.parent and tmp.name.endswith(".png")
        tmp.write_bytes(b"partial")
        raise Boom
    assert out.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["plot.png"]


def test_a_failed_replace_removes_the_temporary(tmp_path: Path) -> None:
    out = tmp_path / "is-a-dir"
    (out / "inside").mkdir(parents=True)
    with pytest.raises(OSError):
        A.atomic_write_bytes(out, b"x")  # os.replace cannot put a file over a directory
    assert [p.name for p in tmp_path.iterdir()] == ["is-a-dir"]


def test_a_writer_that_wrote_nothing_raises_cleanly(tmp_path: Path) -> None:
    with pytest.raises(Boom), A.atomic_path(tmp_path / "never"):
        raise Boom
    assert list(tmp_path.iterdir()) == []


def _tree(path: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in path.iterdir()}


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_replace_dir_swaps_in_the_new_version(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, exchange: bool
) -> None:
    if not exchange:
        monkeypatch.setattr(A, "_exchange", lambda a, b: False)
    out, tmp = tmp_path / "out", A.tmp_sibling(tmp_path / "out")
    out.mkdir()
    (out / "old.txt").write_text("old")
    tmp.mkdir()
    (tmp / "new.txt").write_text("new")
    A.replace_dir(tmp, out)
    assert _tree(out) == {"new.txt": "new"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_replace_dir_to_a_new_name(tmp_path: Path) -> None:
    tmp = tmp_path / "t"
    tmp.mkdir()
    (tmp / "f").write_text("x")
    A.replace_dir(tmp, tmp_path / "out")
    assert _tree(tmp_path / "out") == {"f": "x"} and not tmp.exists()


def test_fsync_tree_accepts_a_directory_of_files(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    (tmp_path / "sub").mkdir()
    A.fsync_tree(tmp_path)


def test_pid_alive() -> None:
    assert A.pid_alive(os.getpid())
    assert not A.pid_alive(_dead_pid())


def test_cleanup_stale_removes_dead_temporaries_and_keeps_live_ones(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    pid = _dead_pid()
    dead = tmp_path / f"out.tmp-{pid}"
    mine = A.tmp_sibling(out)
    other = tmp_path / f"out.json.tmp-{pid}"  # out.json's temporary, not out's
    for d in (dead, mine, other):
        d.mkdir()
    A.cleanup_stale(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["out", mine.name, other.name])


def test_cleanup_stale_restores_an_old_version_left_mid_swap(tmp_path: Path) -> None:
    out = tmp_path / "out"
    old = tmp_path / f"out.old-{_dead_pid()}"
    old.mkdir()
    (old / "f").write_text("previous")
    A.cleanup_stale(out)
    assert _tree(out) == {"f": "previous"} and not old.exists()


def test_cleanup_stale_without_a_parent_does_nothing(tmp_path: Path) -> None:
    A.cleanup_stale(tmp_path / "missing" / "out")
