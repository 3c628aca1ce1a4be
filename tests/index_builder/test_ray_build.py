"""``evpr index build --ray`` (#14) on a local Ray cluster started here: the same index as the
local build, an actor killed mid-build, resuming from finished shards, a clear error without
Ray."""

from __future__ import annotations

import os
import signal
import sqlite3
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from index_testutil import image_db

from evpr.core.errors import IndexDirError
from index_builder.build import main as build_main

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray cluster of 2 CPUs for the module (the builder reuses it)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _vectors(index_dir: Path) -> np.ndarray:
    import faiss

    index = faiss.read_index(str(index_dir / "index.faiss"))
    return index.reconstruct_n(0, index.ntotal)


def _same_index(a: Path, b: Path, exact: bool = True) -> None:
    """The same index: byte for byte (same shards and batches), else equal descriptors up to
    float rounding (other batch sizes); the same edge maps either way."""
    fa, fb = np.load(a / "cls_features.f16.npy"), np.load(b / "cls_features.f16.npy")
    np.testing.assert_array_equal(np.load(a / "edges.u1.npy"), np.load(b / "edges.u1.npy"))
    if exact:
        assert (a / "index.faiss").read_bytes() == (b / "index.faiss").read_bytes()
        np.testing.assert_array_equal(fa, fb)
    else:
        np.testing.assert_allclose(_vectors(a), _vectors(b), atol=1e-5)
        np.testing.assert_allclose(fa.astype(np.float32), fb.astype(np.float32), atol=1e-2)
    rows = [
        sqlite3.connect(d / "metadata.sqlite").execute("SELECT * FROM images ORDER BY row").fetchall()
        for d in (a, b)
    ]  # fmt: skip
    assert rows[0] == rows[1] and len(rows[0]) > 0


@pytest.fixture(scope="module")
def db(tmp_path_factory) -> Path:
    return image_db(tmp_path_factory.mktemp("raydb"), 300)


@pytest.fixture(scope="module")
def local_index(db, toy_models, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "idx"
    return build_main(images_csv=db, models=toy_models, out=out, shard_size=25, threads=1)


def test_ray_build_equals_local(local_ray, db, toy_models, local_index, tmp_path):
    out = build_main(
        images_csv=db,
        models=toy_models,
        out=tmp_path / "idx",
        shard_size=25,
        threads=1,
        ray="local",
        workers=2,
    )
    _same_index(local_index, out)
    import json

    build = json.loads((out / "manifest.json").read_text())["build"]
    assert build["embedding"]["ray"] == {"address": "local", "workers": 2}
    assert build["embedding"]["images"] == 300


def _actor_pids() -> list[int]:
    """Processes of the embedding actors (Ray titles them after the actor class)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if b"ShardEmbedder" in cmd:
            pids.append(int(proc.name))
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds actors in /proc")
def test_actor_killed_mid_build_is_retried(local_ray, db, toy_models, local_index, tmp_path):
    out, work = tmp_path / "idx", tmp_path / "work"
    killed: list[int] = []

    def killer() -> None:  # SIGKILL the actor once a first shard is written, not all
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            done = len(list(work.glob("shard-*.json"))) if work.exists() else 0
            pids = _actor_pids()
            if done >= 1 and pids:
                if done >= 50:
                    return  # too late: the build is (nearly) over
                os.kill(pids[0], signal.SIGKILL)
                killed.append(done)
            time.sleep(0.02)

    t = threading.Thread(target=killer)
    t.start()
    build_main(
        images_csv=db,
        models=toy_models,
        out=out,
        shard_size=5,  # 60 shards: the kill lands while most are left
        threads=1,
        ray="local",
        workers=1,
        work_dir=work,
    )
    t.join()
    assert killed, "the actor was not killed while shards were left (the build was too fast)"
    _same_index(local_index, out, exact=False)


def test_resumes_from_finished_shards(local_ray, db, toy_models, local_index, tmp_path):
    """Shards an interrupted build finished (here: the first 4, embedded locally) are not
    redone on Ray, and the index is the same."""
    from evpr.runtime.models import ModelBundle
    from index_builder.embed import embed_all
    from index_builder.ray_embed import embed_all_ray
    from index_builder.shards import WorkDir
    from index_builder.sources import csv_records

    records = csv_records(db)
    bundle = ModelBundle.load(toy_models, threads=1)
    work = WorkDir(tmp_path / "work", {"k": 1})
    embed_all(bundle, records[:100], work, 25, 16, False)  # shards 0-3
    stats = embed_all_ray(bundle, toy_models, records, work, 25, 16, False, "local", 2, 1)
    assert stats["images"] == 200  # shards 4-11 only
    retr = np.concatenate([np.asarray(work.read(i).retr) for i in range(12)])
    assert [r for i in range(12) for r in work.read(i).rows] == list(range(300))
    np.testing.assert_array_equal(retr, _vectors(local_index))
    work.close()


def test_bad_image_on_ray(local_ray, toy_models, tmp_path):
    """A corrupt image fails the Ray build with the local build's error (a BadImageError naming
    it and --skip-bad), and --skip-bad skips it as locally."""
    from index_builder.sources import BadImageError, csv_records

    csv = image_db(tmp_path / "db", 30)
    bad = csv_records(csv)[7].path
    bad.write_bytes(b"not an image")
    with pytest.raises(BadImageError, match=r"not a decodable image .*row 7.*--skip-bad"):
        build_main(
            images_csv=csv, models=toy_models, out=tmp_path / "a", shard_size=10, ray="local"
        )
    out = build_main(
        images_csv=csv, models=toy_models, out=tmp_path / "b", shard_size=10, ray="local",
        skip_bad=True,
    )  # fmt: skip
    import json

    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["count"] == 29 and manifest["skipped"]["count"] == 1


def test_workers_without_ray_is_an_error(db, toy_models, tmp_path):
    with pytest.raises(IndexDirError, match="--workers sets the embedding actors of --ray"):
        build_main(images_csv=db, models=toy_models, out=tmp_path / "idx", workers=4)


def test_without_ray_a_clear_error(db, toy_models, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(IndexDirError, match=r"needs Ray; install the scale extra: pip install"):
        build_main(images_csv=db, models=toy_models, out=tmp_path / "idx", ray="local")
    assert not (tmp_path / "idx").exists()
