"""IndexStore: loading, search, features, metadata, validation. Index dirs are written with the
builder's assembler from random descriptors (no models needed), plus the real ``tiny_index``."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from evpr.core.errors import IndexDirError
from evpr.events.edges import EdgeConfig, pack_edges
from evpr.runtime.index_store import EDGES_FILE, EdgeLayout, IndexStore
from index_builder.assemble import assemble
from index_builder.sources import ImageRecord

N, DR, F = 200, 16, 6
# The edge maps' grid: 13 x 10 cells (not a multiple of 8: the last byte is padded)
LAYOUT = EdgeLayout(13, 10, (26, 21), EdgeConfig())


def _data(seed: int = 0):
    rng = np.random.default_rng(seed)
    retr = rng.normal(size=(N, DR)).astype(np.float32)
    retr /= np.linalg.norm(retr, axis=1, keepdims=True)
    cls = rng.normal(size=(N, F)).astype(np.float32)
    recs = [
        ImageRecord(f"im{i}", Path(f"/data/im{i}.png"), -27 + i * 1e-4, 153 + i * 2e-4, 10 * i)
        for i in range(N)
    ]
    return retr, cls, recs


def _edges(seed: int = 0) -> np.ndarray:
    """bool (N, 10, 13) random edge maps."""
    return np.random.default_rng(seed).random((N, LAYOUT.height, LAYOUT.width)) < 0.2


def write_index(
    dest: Path, factory: str = "Flat", seed: int = 0, extra=None, with_edges: bool = False
) -> Path:
    """An index of ``_data(seed)`` in two parts (with ``_edges(seed)`` when ``with_edges``)."""
    retr, cls, recs = _data(seed)
    columns = [retr, cls, recs] + ([pack_edges(_edges(seed))] if with_edges else [])
    dest.mkdir(parents=True)

    def parts():
        return [tuple(c[:70] for c in columns), tuple(c[70:] for c in columns)]

    layout = LAYOUT if with_edges else None
    assemble(dest, parts, N, DR, F, factory, train_sample=retr, extra=extra, edges=layout)
    return dest


@pytest.fixture(scope="module")
def flat_dir(tmp_path_factory) -> Path:
    return write_index(tmp_path_factory.mktemp("store") / "idx")


def test_search_features_metadata(flat_dir):
    retr, cls, recs = _data()
    store = IndexStore.load(flat_dir, verify=True)
    assert len(store) == N and store.retrieval_dim == DR and store.cls_dim == F
    d, ids = store.search(retr[[5, 150]], 4)
    assert d.shape == ids.shape == (2, 4) and ids.dtype == np.int64
    assert ids[:, 0].tolist() == [5, 150]  # exact index: every descriptor finds itself
    np.testing.assert_allclose(d[:, 0], 0, atol=1e-5)
    assert np.all(np.diff(d, axis=1) >= 0)
    brute = ((retr[5] - retr) ** 2).sum(1)
    np.testing.assert_array_equal(ids[0], np.argsort(brute)[:4])
    # 1-D query, k clamped to the index size
    _, all_ids = store.search(retr[0], N + 10)
    assert sorted(all_ids[0].tolist()) == list(range(N))

    feats = store.cls_features(ids[0])
    assert feats.dtype == np.float32 and feats.shape == (4, F)
    np.testing.assert_allclose(feats, cls[ids[0]].astype(np.float16).astype(np.float32))
    assert store.cls_features(ids).shape == (2, 4, F)
    assert isinstance(store._cls, np.memmap)  # features are memory-mapped, not loaded

    meta = store.metadata([150, 5, 150])
    assert [m["id"] for m in meta] == ["im150", "im5", "im150"]
    assert meta[1] == {
        "row": 5,
        "id": "im5",
        "lat": recs[5].lat,
        "lon": recs[5].lon,
        "timestamp": 50,
        "path": "/data/im5.png",
    }
    np.testing.assert_allclose(store.locations()[7], [recs[7].lat, recs[7].lon])
    assert store.manifest["count"] == N and store.manifest["factory"] == "Flat"


def test_bad_queries_and_ids(flat_dir):
    store = IndexStore.load(flat_dir)
    with pytest.raises(IndexDirError, match=r"\(B, 16\)"):
        store.search(np.zeros((1, DR + 1), np.float32), 3)
    with pytest.raises(IndexDirError, match="NaN"):
        store.search(np.full((1, DR), np.nan, np.float32), 3)
    with pytest.raises(IndexDirError, match="out of range"):
        store.cls_features([0, N])
    with pytest.raises(IndexDirError, match="out of range"):
        store.metadata([-1])


def test_concurrent_readers(flat_dir):
    retr, _, _ = _data()
    store = IndexStore.load(flat_dir)
    errors = []

    def work(i):
        try:
            for j in range(20):
                q = (i * 20 + j) % N
                _, ids = store.search(retr[q], 3)
                assert ids[0, 0] == q
                assert store.metadata(ids[0])[0]["id"] == f"im{q}"
        except Exception as exc:  # noqa: BLE001 (collected and asserted below)
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def test_missing_file(flat_dir, tmp_path):
    d = _copy(flat_dir, tmp_path)
    (d / "cls_features.f16.npy").unlink()
    with pytest.raises(IndexDirError, match="missing file.*cls_features.f16.npy"):
        IndexStore.load(d)
    (d / "manifest.json").unlink()
    with pytest.raises(IndexDirError, match="manifest.json: missing"):
        IndexStore.load(d)
    with pytest.raises(IndexDirError, match="no such index directory"):
        IndexStore.load(tmp_path / "nowhere")


def test_count_mismatch(flat_dir, tmp_path):
    d = _copy(flat_dir, tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["count"] = N + 1
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(IndexDirError, match=f"holds {N} vectors, manifest count is {N + 1}"):
        IndexStore.load(d)


def test_features_from_another_index(flat_dir, tmp_path):
    d = _copy(flat_dir, tmp_path)
    np.save(d / "cls_features.f16.npy", np.zeros((N - 1, F), np.float16))
    with pytest.raises(IndexDirError, match=r"shape \(199, 6\)"):
        IndexStore.load(d)


def test_bad_checksum_on_verify(flat_dir, tmp_path):
    d = _copy(flat_dir, tmp_path)
    import sqlite3

    con = sqlite3.connect(d / "metadata.sqlite")
    con.execute("UPDATE images SET lat = 0 WHERE row = 3")
    con.commit()
    con.close()
    IndexStore.load(d)  # structurally fine: only the checksum tells
    with pytest.raises(IndexDirError, match="metadata.sqlite sha256"):
        IndexStore.load(d, verify=True)


def test_garbage_index_file(flat_dir, tmp_path):
    d = _copy(flat_dir, tmp_path)
    (d / "index.faiss").write_bytes(b"not an index")
    with pytest.raises(IndexDirError, match="index.faiss: unreadable FAISS index"):
        IndexStore.load(d)


def test_ivf_search_params(tmp_path):
    d = write_index(tmp_path / "ivf", factory="IVF4,Flat")
    store = IndexStore.load(d)
    assert store.manifest["search_params"] == "nprobe=4"
    retr, _, _ = _data()
    _, ids = store.search(retr[:20], 1)
    assert (ids[:, 0] == np.arange(20)).all()  # nprobe = nlist: exhaustive
    with pytest.raises(IndexDirError, match="bad search parameters"):
        IndexStore.load(d, search_params="nonsense=3")


class _Bundle:
    def __init__(self, files, precision="fp32", retrieval_dim=DR):
        self.identity = {"files": files, "precision": precision, "retrieval_dim": retrieval_dim}


def test_check_models(tmp_path):
    files = {"image_branch.onnx": "a" * 64, "event_branch.onnx": "b" * 64}
    extra = {"models": {"files": files, "identity": {"files": files, "precision": "fp32"}}}
    store = IndexStore.load(write_index(tmp_path / "m", extra=extra))
    assert store.check_models(_Bundle(files)) is None
    other = {**files, "event_branch.onnx": "c" * 64}
    assert "event_branch.onnx" in store.check_models(_Bundle(other))
    assert "int8" in store.check_models(_Bundle(files, precision="int8"))
    assert store.graphs == "fp32"
    assert store.check_models(_Bundle(files, precision="bf16")) is None  # bf16 reads fp32 graphs
    assert "retrieval_dim" in store.check_models(_Bundle(files, retrieval_dim=DR * 2))


def test_real_tiny_index(tiny_index, tiny_models):
    """The index of the tiny route, built by the real pipeline, opens and matches its models."""
    from evpr.runtime.models import ModelBundle

    store = IndexStore.load(tiny_index, verify=True)
    bundle = ModelBundle.load(tiny_models)
    assert store.check_models(bundle) is None
    assert store.retrieval_dim == bundle.retrieval_dim and store.cls_dim == bundle.cls_dim
    meta = store.metadata(range(len(store)))
    assert all(m["id"].startswith("daytime/") for m in meta)
    import cv2

    img = cv2.imread(meta[0]["path"])
    retr, cls = bundle.embed_images([img])
    _, ids = store.search(retr, 1)
    assert ids[0, 0] == 0  # a database image retrieves itself
    np.testing.assert_allclose(store.cls_features([0])[0], cls[0], rtol=1e-2, atol=1e-2)


def test_route_order(flat_dir, tmp_path):
    """Records without routes: no route order; with routes: numbered by first appearance."""
    assert IndexStore.load(flat_dir).route_order() is None
    retr, cls, recs = _data()
    routed = [
        ImageRecord(r.id, r.path, r.lat, r.lon, r.timestamp, ("a", "b", None)[i % 3], float(i))
        for i, r in enumerate(recs)
    ]
    dest = tmp_path / "routed"
    dest.mkdir()
    assemble(dest, lambda: [(retr, cls, routed)], N, DR, F, "Flat", train_sample=retr)
    store = IndexStore.load(dest, verify=True)
    routes, positions = store.route_order()
    assert routes[:4].tolist() == [0, 1, -1, 0] and positions[3] == 3.0
    assert np.isnan(positions[2]) and store.route_order()[0] is routes  # read once
    assert not routes.flags.writeable and not store.locations().flags.writeable


@pytest.mark.parametrize("factory", ["Flat", "IVF4,Flat", "PCA8,IVF4,SQ8", "HNSW8", "PCA8,Flat"])
def test_memory_mapped_load_of_every_kind(tmp_path, factory):
    """``mmap_index`` (several serving processes) loads every kind of factory and searches as
    the in-memory index does: IVF indexes refuse IO_FLAG_MMAP_IFC and are mapped with
    IO_FLAG_MMAP alone."""
    d = write_index(tmp_path / "idx", factory)
    q = _data()[0][:12]
    mem = IndexStore.load(d).search(q, 5)
    mapped = IndexStore.load(d, mmap_index=True).search(q, 5)
    np.testing.assert_array_equal(mapped[1], mem[1])
    np.testing.assert_allclose(mapped[0], mem[0], rtol=1e-6)


@pytest.fixture(scope="module")
def edge_dir(tmp_path_factory) -> Path:
    return write_index(tmp_path_factory.mktemp("edges") / "idx", with_edges=True)


def test_edge_maps(edge_dir):
    store = IndexStore.load(edge_dir, verify=True)
    assert store.has_edges and store.edge_layout == LAYOUT
    assert store.edge_grid == (13, 10) and store.edge_config == EdgeConfig()
    assert store.manifest["edges"] == LAYOUT.to_manifest()
    assert store.manifest["edges"]["frame_grid"] == [26, 21]
    assert isinstance(store._edges, np.memmap) and not store._edges.flags.writeable
    edges = _edges()
    ids = np.array([199, 3, 70, 69, 3])
    got = store.edges(ids)
    assert got.dtype == bool and got.shape == (5, 10, 13)
    np.testing.assert_array_equal(got, edges[ids])
    assert store.edges(ids.reshape(5, 1)).shape == (5, 1, 10, 13)
    assert store.packed_edges(ids).shape == (5, 10, 2)
    with pytest.raises(IndexDirError, match="out of range"):
        store.edges([N])


def test_index_without_edge_maps(flat_dir):
    store = IndexStore.load(flat_dir, verify=True)
    assert not store.has_edges and store.edge_layout is None
    assert store.edge_config is None and store.edge_grid is None
    assert "edges" not in store.manifest and not (flat_dir / EDGES_FILE).exists()
    with pytest.raises(IndexDirError, match="no edge maps"):
        store.edges([0])


def test_edge_maps_of_another_shape(edge_dir, tmp_path):
    d = _copy(edge_dir, tmp_path)
    packed = pack_edges(_edges())
    for wrong in (packed[:-1], packed[:, :, :1], packed.astype(np.int16)):
        np.save(d / EDGES_FILE, wrong)
        with pytest.raises(IndexDirError, match=r"edges.u1.npy: expected uint8 \(200, 10, 2\)"):
            IndexStore.load(d)
    with (d / EDGES_FILE).open("wb") as f:  # a header promising more rows than the file has
        np.lib.format.write_array_header_1_0(
            f, {"descr": "|u1", "fortran_order": False, "shape": (N, 10, 2)}
        )
        f.write(packed[:10].tobytes())
    with pytest.raises(IndexDirError, match="edges.u1.npy: unreadable"):
        IndexStore.load(d)


def test_corrupt_edge_maps_on_verify(edge_dir, tmp_path):
    d = _copy(edge_dir, tmp_path)
    with (d / EDGES_FILE).open("r+b") as f:
        f.seek(-1, 2)
        f.write(b"\xff")
    IndexStore.load(d)  # structurally fine: only the checksum tells
    with pytest.raises(IndexDirError, match="edges.u1.npy sha256"):
        IndexStore.load(d, verify=True)
    m = json.loads((d / "manifest.json").read_text())
    del m["checksums"][EDGES_FILE]
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(IndexDirError, match="no checksum for edges.u1.npy"):
        IndexStore.load(d, verify=True)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"width": 12}, "not the check's grid"),
        ({"file": "other.npy"}, "file is 'other.npy'"),
        ({"config": {"downsample": 0}}, "bad 'edges' block.*downsample"),
        ({"config": {"colour": 1}}, "unknown edge-check parameters"),
        ({"frame_grid": [26]}, "bad 'edges' block"),
    ],
)
def test_bad_edges_block(edge_dir, tmp_path, change, message):
    d = _copy(edge_dir, tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["edges"].update(change)
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(IndexDirError, match=message):
        IndexStore.load(d)


def test_parts_must_match_the_edge_layout(tmp_path):
    retr, cls, recs = _data()
    packed = pack_edges(_edges())
    cases = [
        ([(retr, cls, recs)], LAYOUT, "expected \\(retr, cls, records, edges\\)"),
        ([(retr, cls, recs, packed)], None, "expected \\(retr, cls, records\\)"),
        ([(retr, cls, recs, packed[:, :9])], LAYOUT, "edge maps uint8 \\(200, 9, 2\\)"),
    ]
    for i, (parts, layout, message) in enumerate(cases):
        (tmp_path / str(i)).mkdir()
        with pytest.raises(IndexDirError, match=message):
            assemble(tmp_path / str(i), lambda p=parts: p, N, DR, F, "Flat", edges=layout)
