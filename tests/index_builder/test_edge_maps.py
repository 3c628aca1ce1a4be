"""The edge maps of an index (the edge check, :mod:`evpr.events.edges`): written by a build
(resumed or not), kept aligned with the rows by add/remove, checked on load and by verify;
indexes built before them still load, search and update."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from index_testutil import image_db, write_csv, write_images, write_toy_models

import index_builder.embed as embed_mod
from evpr.core.errors import IndexDirError
from evpr.core.hashing import sha256_file
from evpr.runtime.index_store import EDGES_FILE, IndexStore
from evpr.runtime.models import ModelBundle
from index_builder.build import main as build_main
from index_builder.info import format_info, info
from index_builder.update import add, remove
from index_builder.verify import verify


@pytest.fixture(scope="module")
def bundle(toy_models: Path) -> ModelBundle:
    return ModelBundle.load(toy_models)


def _source_edges(bundle: ModelBundle, store: IndexStore, rows) -> np.ndarray:
    """bool (K, h, w): the edge maps of rows ``rows`` recomputed from their source images."""
    images = [cv2.imread(m["path"]) for m in store.metadata(rows)]
    return bundle.image_edges(images)


def _edges_by_id(store: IndexStore) -> dict[str, np.ndarray]:
    rows = np.arange(len(store))
    return dict(zip([m["id"] for m in store.metadata(rows)], store.edges(rows), strict=True))


def _strip_edges(index_dir: Path) -> None:
    """Make ``index_dir`` look like an index built before the edge check."""
    (index_dir / EDGES_FILE).unlink()
    path = index_dir / "manifest.json"
    m = json.loads(path.read_text())
    del m["edges"], m["checksums"][EDGES_FILE], m["sizes"][EDGES_FILE]
    path.write_text(json.dumps(m))


def _new_images_csv(root: Path, n: int) -> Path:
    """``n`` images unlike the database's (another seed), ids ``new-<i>``."""
    paths = write_images(root / "imgs", n, seed=7)
    rows = [
        {"path": p, "lat": -26.0, "lon": 152.0 + i * 1e-4, "id": f"new-{i}"}
        for i, p in enumerate(paths)
    ]
    return write_csv(root / "new.csv", rows)


def test_build_writes_edge_maps(toy_models, db_csv, tmp_path, bundle):
    out = build_main(
        images_csv=db_csv, models=toy_models, out=tmp_path / "idx", shard_size=16, batch_size=7
    )
    store = IndexStore.load(out, verify=True)
    cfg, (fw, fh) = bundle.edge_config, bundle.frame_grid
    w, h = cfg.grid(fw, fh)
    assert store.has_edges and store.edge_grid == (w, h) and store.edge_config == cfg
    m = store.manifest
    assert m["edges"] == {
        "file": EDGES_FILE,
        "width": w,
        "height": h,
        "frame_grid": [fw, fh],
        "config": cfg.to_dict(),
    }
    assert m["checksums"][EDGES_FILE] == sha256_file(out / EDGES_FILE)
    raw = np.load(out / EDGES_FILE)
    assert raw.dtype == np.uint8 and raw.shape == (40, h, (w + 7) // 8)
    rows = np.array([39, 0, 17, 16, 15])  # across shards and batches, unsorted
    got = store.edges(rows)
    assert got.dtype == bool and got.shape == (5, h, w)
    np.testing.assert_array_equal(got, _source_edges(bundle, store, rows))
    assert got.any(axis=(1, 2)).all()  # the blocky images have edges
    assert not np.array_equal(got[0], got[1])
    assert store.edges([]).shape == (0, h, w)
    with pytest.raises(IndexDirError, match="out of range"):
        store.edges([40])
    assert f"{w} x {h}" in format_info(info(out)) and info(out)["edges"] == m["edges"]


def test_resume_keeps_edge_maps(toy_models, db_csv, tmp_path, monkeypatch, bundle):
    """A resumed build has the edge maps of a fresh one; shards written without edge maps (a
    build from before them) are redone."""
    real, calls = embed_mod.embed_shard, []

    def flaky(bundle, records, first_row, *a, **k):
        calls.append(first_row)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(bundle, records, first_row, *a, **k)

    monkeypatch.setattr(embed_mod, "embed_shard", flaky)
    out = tmp_path / "idx"
    with pytest.raises(KeyboardInterrupt):
        build_main(images_csv=db_csv, models=toy_models, out=out, shard_size=8)
    (tmp_path / ".idx.work" / "shard-00001.edges.npy").unlink()  # as an older build left it
    calls.clear()
    build_main(images_csv=db_csv, models=toy_models, out=out, shard_size=8)
    assert calls == [8, 24, 32]  # shards 0 and 2 reused, 1 redone
    monkeypatch.undo()
    fresh = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "fresh")
    np.testing.assert_array_equal(np.load(out / EDGES_FILE), np.load(fresh / EDGES_FILE))
    store = IndexStore.load(out, verify=True)
    rows = np.arange(40)
    np.testing.assert_array_equal(store.edges(rows), _source_edges(bundle, store, rows))


def test_add_remove_keep_edges_aligned(toy_models, tmp_path, bundle):
    out = build_main(
        images_csv=image_db(tmp_path / "db", 20), models=toy_models, out=tmp_path / "i"
    )
    store = IndexStore.load(out)
    before = _edges_by_id(store)
    store.close()

    add(out, _new_images_csv(tmp_path / "new", 5), toy_models, batch_size=2)
    store = IndexStore.load(out, verify=True)
    after = _edges_by_id(store)
    assert len(after) == 25 and store.manifest["edges"]["width"] == store.edge_grid[0]
    for i, e in before.items():
        np.testing.assert_array_equal(after[i], e)
    new_rows = np.arange(20, 25)
    np.testing.assert_array_equal(store.edges(new_rows), _source_edges(bundle, store, new_rows))
    store.close()

    gone = ["p0", "p7", "new-1", "p19"]
    remove(out, gone)
    store = IndexStore.load(out, verify=True)
    final = _edges_by_id(store)
    assert sorted(final) == sorted(set(after) - set(gone))
    for i, e in final.items():
        np.testing.assert_array_equal(e, after[i])
    assert verify(out, toy_models) == []


def test_old_index_without_edges(toy_models, db_csv, tmp_path, caplog):
    out = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx")
    _strip_edges(out)
    store = IndexStore.load(out, verify=True)
    assert not store.has_edges and store.edge_config is None and store.edge_grid is None
    with pytest.raises(IndexDirError, match="no edge maps.*rebuild"):
        store.edges([0])
    assert store.search(store.faiss_index.reconstruct_n(0, 1), 1)[1][0, 0] == 0
    store.close()
    assert verify(out, toy_models) == []
    assert info(out)["edges"] is None and "none (built before" in format_info(info(out))

    with caplog.at_level(logging.WARNING):
        assert build_main(images_csv=db_csv, models=toy_models, out=out) == out  # kept as it is
    assert "no edge maps" in caplog.text and not (out / EDGES_FILE).exists()

    caplog.clear()
    with caplog.at_level(logging.WARNING):
        add(out, _new_images_csv(tmp_path / "new", 3), toy_models)
        remove(out, ["p1", "new-0"])
    assert caplog.text.count("edge check is unavailable") == 2
    store = IndexStore.load(out, verify=True)
    assert len(store) == 41 and not store.has_edges and "edges" not in store.manifest
    assert not (out / EDGES_FILE).exists() and verify(out) == []


def test_other_edge_parameters(toy_models, db_csv, tmp_path):
    """Models whose model.json changes only the edge check: the index is not up to date, and
    images embedded with them cannot be added to it."""
    out = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx")
    other = write_toy_models(tmp_path / "other")  # the same graphs
    mj = json.loads((other / "model.json").read_text())
    (other / "model.json").write_text(json.dumps({**mj, "edge_check": {"downsample": 4}}))
    with pytest.raises(IndexDirError, match="different edge-check parameters; pass --overwrite"):
        build_main(images_csv=db_csv, models=other, out=out)
    with pytest.raises(IndexDirError, match="other edge-check parameters"):
        add(out, _new_images_csv(tmp_path / "new", 2), other)
    build_main(images_csv=db_csv, models=other, out=out, overwrite=True)
    store = IndexStore.load(out, verify=True)
    assert store.edge_grid == (346 // 4, 260 // 4) and store.edge_config.downsample == 4


def test_corrupt_edge_maps_are_caught(toy_models, db_csv, tmp_path):
    out = build_main(images_csv=db_csv, models=toy_models, out=tmp_path / "idx")
    path = out / EDGES_FILE
    data = path.read_bytes()
    path.write_bytes(data[:-5] + bytes(b ^ 0xFF for b in data[-5:]))  # same size, flipped
    IndexStore.load(out)  # structurally fine: only the checksum tells
    assert any(p.startswith(f"{EDGES_FILE} sha256") for p in verify(out))
    path.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(IndexDirError, match=f"{EDGES_FILE}: unreadable"):
        IndexStore.load(out)
    assert verify(out)
    path.unlink()
    with pytest.raises(IndexDirError, match=f"missing file.*{EDGES_FILE}"):
        IndexStore.load(out)
    assert f"{EDGES_FILE} is missing" in verify(out)
