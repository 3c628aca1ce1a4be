"""index_builder.build.main with toy ONNX models: contents, factories, skip/overwrite, bad
images, resume, dataset source, and the real ``tiny_index``."""

from __future__ import annotations

import json
import sqlite3

import cv2
import numpy as np
import pytest
from index_testutil import CLS_DIM, RETR_DIM, image_db, small_dataset

import index_builder.embed as embed_mod
from evpr.core.errors import EvprError, IndexDirError
from evpr.core.hashing import sha256_file
from evpr.runtime.index_store import IndexStore
from evpr.runtime.models import ModelBundle
from index_builder.build import main as build_main
from index_builder.sources import BadImageError
from index_builder.verify import verify


def test_csv_build_contents(toy_models, db_csv, tmp_path):
    out = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx", shard_size=16)
    assert sorted(p.name for p in out.iterdir()) == [
        "cls_features.f16.npy",
        "edges.u1.npy",
        "index.faiss",
        "manifest.json",
        "metadata.sqlite",
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db", "idx"]  # no tmp or work dir left
    m = json.loads((out / "manifest.json").read_text())
    assert (m["count"], m["retrieval_dim"], m["cls_dim"], m["factory"]) == (
        40,
        RETR_DIM,
        CLS_DIM,
        "Flat",
    )
    assert m["checksums"]["index.faiss"] == sha256_file(out / "index.faiss")
    assert m["models"]["files"]["image_branch.onnx"] == sha256_file(
        toy_models / "image_branch.onnx"
    )
    assert m["models"]["model_json"]["preset"] == "toy"
    assert m["source"]["kind"] == "csv" and m["source"]["csv_sha256"] == sha256_file(db_csv)
    assert m["created"] and m["evpr_version"] and m["skipped"]["count"] == 0

    con = sqlite3.connect(out / "metadata.sqlite")
    rows = con.execute(
        "SELECT row, id, lat, lon, timestamp, path FROM images ORDER BY row"
    ).fetchall()
    assert rows[3] == (3, "p3", -27.0 + 3e-4, 153.0, 1003, str(db_csv.parent / "imgs/img0003.png"))

    bundle = ModelBundle.load(toy_models)
    store = IndexStore.load(out, verify=True)
    imgs = [cv2.imread(str(db_csv.parent / f"imgs/img{i:04d}.png")) for i in (0, 17, 39)]
    retr, cls = bundle.embed_images(imgs)
    _, ids = store.search(retr, 1)
    assert ids[:, 0].tolist() == [0, 17, 39]
    np.testing.assert_allclose(store.cls_features([0, 17, 39]), cls, rtol=2e-3, atol=2e-3)
    assert store.check_models(bundle) is None and verify(out, toy_models) == []


@pytest.mark.parametrize(
    "factory, params",
    [("HNSW16", "efSearch=128"), ("PCAW16,IVF4,Flat", "nprobe=4"), ("IVF4,PQ6x4", "nprobe=4")],
)
def test_compressed_factories(toy_models, tmp_path, factory, params):
    csv = image_db(tmp_path / "db", 120, seed=3)
    out = build_main(
        images_csv=csv, models=toy_models, out=tmp_path / "idx", factory=factory, shard_size=50
    )
    store = IndexStore.load(out)
    assert store.factory == factory and store.manifest["search_params"] == params
    assert store.manifest["train_size"] == (None if factory.startswith("HNSW") else 120)
    if factory.startswith("PCA"):  # the PCA training matrix is not stored, only its projection
        import faiss

        pca = faiss.downcast_VectorTransform(faiss.downcast_index(store.faiss_index).chain.at(0))
        assert pca.PCAMat.size() == 0 and pca.A.size() == 16 * RETR_DIM
    exact = IndexStore.load(build_main(images_csv=csv, models=toy_models, out=tmp_path / "flat"))
    q = np.stack([exact.faiss_index.reconstruct(i) for i in range(0, 120, 3)])
    _, ids = store.search(q, 5)
    hit = np.mean([i * 3 in row for i, row in enumerate(ids)])
    assert hit >= 0.9, f"{factory}: own image in top-5 for only {hit:.0%}"


def test_bad_factory_fails_before_embedding(toy_models, db_csv, tmp_path, monkeypatch):
    monkeypatch.setattr(embed_mod, "embed_shard", lambda *a, **k: pytest.fail("embedded"))
    with pytest.raises(IndexDirError, match="bad FAISS factory string 'IVFxyz'"):
        build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx", factory="IVFxyz")
    with pytest.raises(IndexDirError, match="could not set parameter nprobe"):  # not when served
        build_main(
            images_csv=db_csv, models=toy_models, out=tmp_path / "idx", search_params="nprobe=4"
        )
    with pytest.raises(IndexDirError, match="train-size"):
        build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx", train_size=-5)
    with pytest.raises(IndexDirError, match="cannot train 'IVF64,Flat' on 40"):
        monkeypatch.undo()
        build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx", factory="IVF64,Flat")
    assert not (tmp_path / "idx").exists()


def test_skip_existing_and_overwrite(toy_models, db_csv, tmp_path):
    out = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx")
    before = json.loads((out / "manifest.json").read_text())
    assert build_main(images_csv=db_csv, models=toy_models, out=out) == out
    assert json.loads((out / "manifest.json").read_text()) == before  # kept, not rebuilt
    with pytest.raises(IndexDirError, match=r"different factory \('Flat'\); pass --overwrite"):
        build_main(images_csv=db_csv, models=toy_models, out=out, factory="HNSW8")
    build_main(images_csv=db_csv, models=toy_models, out=out, factory="HNSW8", overwrite=True)
    assert IndexStore.load(out).factory == "HNSW8"
    with pytest.raises(IndexDirError, match="different search parameters"):  # not a silent no-op
        build_main(
            images_csv=db_csv,
            models=toy_models,
            out=out,
            factory="HNSW8",
            search_params="efSearch=8",
        )
    with pytest.raises(IndexDirError, match="could not set parameter nprobe"):  # checked first
        build_main(
            images_csv=db_csv, models=toy_models, out=out, factory="HNSW8", search_params="nprobe=4"
        )
    (tmp_path / "other").mkdir()
    with pytest.raises(IndexDirError, match="exists and is not a valid index"):
        build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "other")


def test_bad_images_stop_or_skip(toy_models, db_csv, tmp_path):
    imgs = db_csv.parent / "imgs"
    (imgs / "img0005.png").unlink()
    (imgs / "img0030.png").write_bytes(b"garbage")
    out = tmp_path / "idx"
    with pytest.raises(
        BadImageError, match=r"img0005.png: 1 of 40 database images missing; pass --skip-bad"
    ):
        build_main(images_csv=db_csv, models=toy_models, out=out)
    (imgs / "img0005.png").write_bytes(b"")
    with pytest.raises(
        BadImageError, match=r"img0005.png: not a decodable image.*row 5.*--skip-bad"
    ):
        build_main(images_csv=db_csv, models=toy_models, out=out, shard_size=8)
    assert not out.exists()
    (imgs / "img0005.png").unlink()
    build_main(images_csv=db_csv, models=toy_models, out=out, skip_bad=True, shard_size=8)
    store = IndexStore.load(out)
    m = store.manifest
    assert len(store) == 38 and m["skipped"]["count"] == 2
    assert {b["path"].rsplit("/", 1)[1] for b in m["skipped"]["images"]} == {
        "img0005.png",
        "img0030.png",
    }
    ids = [r["id"] for r in store.metadata(range(38))]
    assert "p5" not in ids and "p30" not in ids and ids[5] == "p6"


def test_resume_skips_done_shards(toy_models, db_csv, tmp_path, monkeypatch):
    real = embed_mod.embed_shard
    calls, fail_at = [], [3]

    def flaky(bundle, records, first_row, *a, **k):
        calls.append(first_row)
        if len(calls) == fail_at[0]:
            raise KeyboardInterrupt  # the build dies while embedding its third shard
        return real(bundle, records, first_row, *a, **k)

    monkeypatch.setattr(embed_mod, "embed_shard", flaky)
    out = tmp_path / "idx"
    with pytest.raises(KeyboardInterrupt):
        build_main(images_csv=db_csv, models=toy_models, out=out, shard_size=8)
    assert not out.exists() and (tmp_path / ".idx.work").is_dir()
    calls.clear()
    fail_at[0] = None
    build_main(images_csv=db_csv, models=toy_models, out=out, shard_size=8)
    assert calls == [16, 24, 32]  # shards 0 and 1 were reused
    assert len(IndexStore.load(out, verify=True)) == 40
    assert not (tmp_path / ".idx.work").exists()
    # --no-resume / other models start afresh
    out2 = tmp_path / "idx2"
    calls.clear()
    fail_at[0] = 3
    with pytest.raises(KeyboardInterrupt):
        build_main(images_csv=db_csv, models=toy_models, out=out2, shard_size=8)
    calls.clear()
    fail_at[0] = None
    build_main(images_csv=db_csv, models=toy_models, out=out2, shard_size=8, resume=False)
    assert calls == [0, 8, 16, 24, 32]


def test_dataset_source(toy_models, tmp_path):
    ds = small_dataset(tmp_path / "ds")
    out = build_main(
        dataset=ds,
        traverse="night",
        split="test",
        images="aps",
        models=toy_models,
        out=tmp_path / "i",
    )
    store = IndexStore.load(out)
    assert len(store) == 6
    assert store.metadata([0])[0]["id"] == "night/000001"
    assert store.manifest["source"] == {
        **store.manifest["source"],
        "kind": "dataset",
        "traverse": "night",
        "split": "test",
        "images": "aps",
    }
    with pytest.raises(EvprError, match="exactly one of --dataset"):
        build_main(models=toy_models, out=tmp_path / "j")


def test_real_tiny_index(tiny_index, tiny_dataset, tiny_models):
    """The conftest's tiny_index: one row per daytime test sample, verified against its models."""
    from evpr.datasets.format import Dataset

    samples = Dataset.open(tiny_dataset).samples("daytime", "test")
    store = IndexStore.load(tiny_index)
    assert len(store) == len(samples) > 0
    assert [m["timestamp"] for m in store.metadata([0, len(store) - 1])] == [
        samples[0].t_us,
        samples[-1].t_us,
    ]
    assert verify(tiny_index, tiny_models) == []
