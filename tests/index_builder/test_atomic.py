"""A build killed by SIGTERM or SIGKILL leaves no INDEX_DIR, or the previous one intact.

The build runs in a subprocess through the real CLI; a small patch makes it print READY and
pause at the chosen point (after its first shard while embedding, or with the new index
complete in its temporary directory just before the rename), where the test kills it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from evpr.runtime.index_store import IndexStore
from index_builder.build import main as build_main
from index_builder.verify import verify

REPO = Path(__file__).resolve().parents[2]

DRIVER = """
import sys, time
import index_builder.atomic as A, index_builder.embed as E
phase = sys.argv[1]
def pause():
    print("READY", flush=True)
    time.sleep(120)
if phase == "embed":
    real, n = E.embed_shard, [0]
    def embed_shard(*a, **k):
        n[0] += 1
        if n[0] == 2:
            pause()
        return real(*a, **k)
    E.embed_shard = embed_shard
else:
    real_replace = A.replace_dir
    def replace_dir(*a, **k):
        pause()
        return real_replace(*a, **k)
    A.replace_dir = replace_dir  # staged_dir looks it up in index_builder.atomic
from evpr.cli import main
sys.exit(main(["index", "build", *sys.argv[2:]]))
"""


def _killed_build(args: list[str], phase: str, sig: int) -> int:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER, phase, *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == "READY", proc.stderr.read() if proc.poll() is not None else line
        proc.send_signal(sig)
        return proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _args(csv: Path, models: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--images-csv",
        str(csv),
        "--models",
        str(models),
        "--out",
        str(out),
        "--shard-size",
        "8",
        *extra,
    ]


def _siblings(out: Path) -> list[str]:
    return sorted(
        p.name for p in out.parent.iterdir() if p.name.startswith((out.name, f".{out.name}"))
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_killed_first_build_leaves_no_index(toy_models, db_csv, tmp_path, sig):
    out = tmp_path / "idx"
    rc = _killed_build(
        _args(db_csv, toy_models, out), "embed" if sig == signal.SIGTERM else "swap", sig
    )
    assert rc == (130 if sig == signal.SIGTERM else -signal.SIGKILL)
    assert not out.exists()
    left = _siblings(out)
    assert ".idx.work" in left  # the shards done so far stay, for --resume
    if sig == signal.SIGTERM:
        assert left == [".idx.work"]  # SIGTERM cleans up its temporary directory
    else:
        assert any(n.startswith("idx.tmp-") for n in left)  # SIGKILL cannot; the next build does
    calls = []
    import index_builder.embed as E

    real = E.embed_shard
    E.embed_shard = lambda *a, **k: calls.append(a[2]) or real(*a, **k)
    try:
        build_main(images_csv=db_csv, models=toy_models, out=out, shard_size=8)
    finally:
        E.embed_shard = real
    assert calls == ([8, 16, 24, 32] if sig == signal.SIGTERM else [])  # resumed
    assert _siblings(out) == ["idx"] and verify(out) == []


@pytest.mark.parametrize(
    "sig, phase",
    [(signal.SIGKILL, "embed"), (signal.SIGTERM, "swap")],
    ids=["SIGKILL-embed", "SIGTERM-swap"],
)
def test_killed_rebuild_keeps_previous_index(toy_models, db_csv, tmp_path, sig, phase):
    out = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx")
    before = json.loads((out / "manifest.json").read_text())
    rc = _killed_build(
        _args(db_csv, toy_models, out, "--overwrite", "--factory", "HNSW8"), phase, sig
    )
    assert rc != 0
    assert json.loads((out / "manifest.json").read_text()) == before
    assert verify(out) == [] and len(IndexStore.load(out)) == 40
    if sig == signal.SIGTERM:
        assert not any(n.startswith("idx.tmp-") for n in _siblings(out))
    build_main(
        images_csv=db_csv, models=toy_models, out=out, factory="HNSW8", overwrite=True, shard_size=8
    )
    assert IndexStore.load(out).factory == "HNSW8" and _siblings(out) == ["idx"]
