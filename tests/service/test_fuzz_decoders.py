"""The atheris fuzz run of every body decoder, bounded in time (#15; the harness and its seed
corpus are in ``tests/fuzz/``). ``EVPR_FUZZ_SECONDS`` sets the budget (default 20)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("atheris")

FUZZ = Path(__file__).resolve().parents[1] / "fuzz"
SECONDS = int(os.environ.get("EVPR_FUZZ_SECONDS", "20"))


def test_decoders_survive_coverage_guided_fuzzing(tmp_path, capsys):
    corpus = shutil.copytree(FUZZ / "corpus", tmp_path / "corpus")  # libFuzzer adds to it
    seeds = len(list(corpus.iterdir()))
    assert seeds >= 11
    out = subprocess.run(
        [
            sys.executable,
            str(FUZZ / "fuzz_decoders.py"),
            str(corpus),
            f"-max_total_time={SECONDS}",
            "-rss_limit_mb=4096",
            f"-artifact_prefix={tmp_path}/",
        ],
        capture_output=True,
        text=True,
        timeout=SECONDS + 120,
        cwd=FUZZ.parents[1],
    )
    log = out.stdout + out.stderr
    crashes = [p.name for p in tmp_path.iterdir() if p.name.startswith(("crash-", "oom-"))]
    assert out.returncode == 0 and not crashes, (out.returncode, crashes, log[-3000:])
    runs = re.search(r"Done (\d+) runs in (\d+) second", log)
    assert runs, log[-2000:]
    with capsys.disabled():
        print(
            f"\natheris: {runs.group(1)} inputs in {runs.group(2)} s, 0 crashes, corpus "
            f"{seeds} -> {len(list(corpus.iterdir()))} inputs"
        )
