"""evpr index add / remove: a new version with the right ids and searches, the old version
intact when an update dies, clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from evpr.core.errors import IndexDirError
from evpr.runtime.index_store import IndexStore
from index_builder.update import add, remove


@pytest.fixture
def index_copy(tiny_index: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "index"
    shutil.copytree(tiny_index, dst)
    return dst


@pytest.fixture(scope="module")
def new_images_csv(tiny_dataset: Path, tmp_path_factory) -> Path:
    """Five RGB images of another traverse, with ids the index does not have."""
    from evpr.datasets.format import Dataset

    ds = Dataset.open(tiny_dataset)
    trav = next(t for t in ds.traverses if t != "daytime")
    samples = [s for s in ds.samples(trav, split="test") if s.rgb][:5]
    path = tmp_path_factory.mktemp("csv") / "new.csv"
    rows = ["path,lat,lon,id,route,position"]
    rows += [f"{s.rgb},{s.lat},{s.lon},new-{i},extra,{i}" for i, s in enumerate(samples)]
    path.write_text("\n".join(rows) + "\n")
    return path


def _self_top1(store: IndexStore) -> list[str]:
    """For every row, the id of the top-1 neighbour of its own stored vector."""
    vecs = store.faiss_index.reconstruct_n(0, len(store))
    _, rows = store.search(np.asarray(vecs, np.float32), 1)
    return [m["id"] for m in store.metadata(rows[:, 0])]


def test_add_then_remove(index_copy: Path, new_images_csv: Path, tiny_models: Path) -> None:
    before = IndexStore.load(index_copy)
    old_ids = [m["id"] for m in before.metadata(np.arange(len(before)))]
    old_vecs = before.faiss_index.reconstruct_n(0, len(before))
    old_id = before.manifest["index_id"]
    before.close()

    add(index_copy, new_images_csv, tiny_models, batch_size=4)
    after = IndexStore.load(index_copy, verify=True)
    n = len(old_ids)
    assert len(after) == n + 5
    assert after.manifest["version"] == 2 and after.manifest["parent"] == old_id
    assert after.manifest["updates"][-1]["op"] == "add"
    ids = [m["id"] for m in after.metadata(np.arange(len(after)))]
    assert ids[:n] == old_ids and ids[n:] == [f"new-{i}" for i in range(5)]
    np.testing.assert_array_equal(after.faiss_index.reconstruct_n(0, n), old_vecs)  # untouched
    assert _self_top1(after) == ids  # every image, old and new, is its own nearest neighbour
    from evpr.runtime.models import ModelBundle

    assert after.check_models(ModelBundle.load(tiny_models)) is None
    after.close()

    gone = [old_ids[0], old_ids[3], "new-2"]
    remove(index_copy, gone)
    final = IndexStore.load(index_copy, verify=True)
    kept = [i for i in ids if i not in gone]
    assert [m["id"] for m in final.metadata(np.arange(len(final)))] == kept
    assert all(final.find(i) is None for i in gone)
    assert final.find("new-3")["row"] == kept.index("new-3")
    assert final.manifest["version"] == 3 and final.manifest["updates"][-1]["ids"] == sorted(gone)
    assert _self_top1(final) == kept
    assert final.route_order() is not None  # route and position columns survive


def test_a_killed_update_leaves_the_old_version(
    index_copy, new_images_csv, tiny_models, monkeypatch
) -> None:
    manifest = (index_copy / "manifest.json").read_text()

    def die(tmp, out):
        raise KeyboardInterrupt("killed while swapping")

    import index_builder.atomic as atomic

    monkeypatch.setattr(atomic, "replace_dir", die)  # what staged_dir swaps the version in with
    with pytest.raises(KeyboardInterrupt):
        add(index_copy, new_images_csv, tiny_models)
    assert (index_copy / "manifest.json").read_text() == manifest
    assert sorted(p.name for p in index_copy.parent.iterdir()) == ["index"]  # no leftovers
    IndexStore.load(index_copy, verify=True)


def test_update_errors(index_copy, new_images_csv, tiny_models, tmp_path) -> None:
    store = IndexStore.load(index_copy)
    first = store.metadata([0])[0]
    store.close()
    dup = tmp_path / "dup.csv"
    dup.write_text(
        f"path,lat,lon,id\n{first['path']},{first['lat']},{first['lon']},{first['id']}\n"
    )
    with pytest.raises(IndexDirError, match="already in"):
        add(index_copy, dup, tiny_models)
    with pytest.raises(IndexDirError, match="not in"):
        remove(index_copy, ["no-such-image"])
    remove(index_copy, ["no-such-image"], missing_ok=True)  # nothing to do: no new version
    assert json.loads((index_copy / "manifest.json").read_text()).get("version", 1) == 1
    every = [m["id"] for m in IndexStore.load(index_copy).metadata(np.arange(3))]
    with pytest.raises(IndexDirError, match="empty index"):
        store = IndexStore.load(index_copy)
        remove(index_copy, [m["id"] for m in store.metadata(np.arange(len(store)))])
    assert every


def test_cli_add_and_remove(index_copy, new_images_csv, tiny_models, capsys) -> None:
    from evpr.cli import main

    assert (
        main(
            [
                "index",
                "add",
                str(index_copy),
                "--images-csv",
                str(new_images_csv),
                "--models",
                str(tiny_models),
            ]
        )
        == 0
    )
    assert main(["index", "remove", str(index_copy), "--ids", "new-0,new-1"]) == 0
    assert main(["index", "info", str(index_copy)]) == 0
    out = capsys.readouterr().out
    assert "version" in out and "remove 2 images" in out
    assert main(["index", "remove", str(index_copy)]) != 0
