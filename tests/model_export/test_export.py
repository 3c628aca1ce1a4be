"""The exporter on the tiny checkpoint: model.json, ONNX graphs, parity, skip/overwrite, verify."""

from __future__ import annotations

import json
import shutil
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch

from evpr.core.errors import ModelError
from evpr.core.hashing import sha256_file
from evpr.core.preprocess import preprocess_event_frames, preprocess_images
from evpr.learning.model.checkpoint import load_checkpoint
from evpr.runtime.backends import CHECK_INPUTS
from evpr.runtime.models import FP32_FILES, ModelBundle
from model_export import checks
from model_export.checks import verify
from model_export.export import main as export_main


def _meta(model_dir: Path) -> dict:
    return json.loads((model_dir / "model.json").read_text())


def test_model_json_records_everything(tiny_models: Path, tiny_checkpoint: Path) -> None:
    meta = _meta(tiny_models)
    ckpt = torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)
    assert meta["format"] == "evpr-models/1"
    assert meta["preset"] == "tiny" and meta["config"] == ckpt["config"]
    assert meta["preprocess"] == ckpt["preprocess"]
    cfg = ckpt["config"]
    assert meta["retrieval_dim"] == cfg["num_clusters"] * cfg["vlad_dim"]
    assert meta["cls_dim"] == cfg["cls_dim"]
    # the service's defaults, chosen on val in training
    assert meta["rerank_depth"] == ckpt["metrics"]["best_rerank_k"]
    assert meta["rerank"] is ckpt["metrics"]["rerank_helps"] and isinstance(meta["rerank"], bool)
    assert isinstance(meta["opset"], int) and meta["opset"] >= 18
    # with a dataset, the real parity inputs a load on another CPU re-checks runtimes on
    assert set(meta["files"]) == {*FP32_FILES.values(), CHECK_INPUTS}
    for name, sha in meta["files"].items():
        assert sha256_file(tiny_models / name) == sha
    assert meta["checkpoint"]["sha256"] == sha256_file(tiny_checkpoint)
    assert Path(meta["checkpoint"]["path"]) == tiny_checkpoint.resolve()
    assert meta["quantized"] is False and meta["serving_precision"] == "fp32"
    assert datetime.fromisoformat(meta["created"])
    assert meta["evpr_version"]
    # parity ran on real test-split inputs of the dataset and passed
    par = meta["parity"]
    assert par["passed"] is True
    assert par["inputs"]["source"] == "dataset" and par["inputs"]["split"] == "test"
    assert par["inputs"]["n_query"] > 0 and par["inputs"]["n_database"] > 0
    assert par["ranking"]["n_changed"] == 0 and par["ranking"]["k"] >= 1
    assert par["event_branch"]["retrieval"]["max_rel"] <= par["tolerance"]["rtol"]
    assert not list(tiny_models.parent.glob("*.tmp-*"))


def test_graphs_have_metadata_and_dynamic_axes(tiny_models: Path) -> None:
    meta = _meta(tiny_models)
    expect = {
        "event_branch.onnx": (["frame"], ["retrieval", "classification"]),
        "image_branch.onnx": (["image"], ["retrieval", "classification"]),
        "reranker.onnx": (["query", "candidates"], ["scores"]),
    }
    for name, (ins, outs) in expect.items():
        model = onnx.load(str(tiny_models / name))
        props = {p.key: p.value for p in model.metadata_props}
        assert json.loads(props["evpr.preprocess"]) == meta["preprocess"]
        assert props["evpr.checkpoint_sha256"] == meta["checkpoint"]["sha256"]
        assert [i.name for i in model.graph.input] == ins
        assert [o.name for o in model.graph.output] == outs
        for i in model.graph.input:
            assert i.type.tensor_type.shape.dim[0].dim_param, f"{name}:{i.name} batch is fixed"
    rer = onnx.load(str(tiny_models / "reranker.onnx"))
    assert rer.graph.input[1].type.tensor_type.shape.dim[1].dim_param, "K is fixed"
    # the CBP's FFTs are folded into matrix products (DenseReranker): no slow DFT node
    assert not any(n.op_type == "DFT" for n in rer.graph.node), "the reranker graph has a DFT"
    assert any(n.op_type == "MatMul" for n in rer.graph.node)


def _real_inputs(dataset: Path, spec: dict, n: int = 5):
    from model_export.inputs import query_and_database

    q, d = query_and_database(dataset, spec, {"query": "event", "database": "rgb"}, n, n)
    return q.frames, [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in d.paths]


def test_bundle_equals_torch(tiny_models: Path, tiny_checkpoint: Path, tiny_dataset: Path) -> None:
    net, ckpt = load_checkpoint(tiny_checkpoint, "cpu")
    bundle = ModelBundle.load(tiny_models, threads=1)
    frames, images = _real_inputs(tiny_dataset, ckpt["preprocess"])
    retr, cls = bundle.embed_event_frames(np.stack(frames))
    iretr, icls = bundle.embed_images(images)
    with torch.inference_mode():
        x = torch.from_numpy(preprocess_event_frames(np.stack(frames), ckpt["preprocess"]["event"]))
        tr, tc = net.event_branch(x)
        y = torch.from_numpy(preprocess_images(images, ckpt["preprocess"]["image"]))
        itr, itc = net.image_branch(y)
        ts = net.reranker(tc[:1], itc[None]).numpy()[0]
    np.testing.assert_allclose(retr, tr.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(cls, tc.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(iretr, itr.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(icls, itc.numpy(), rtol=1e-4, atol=1e-5)
    scores = bundle.rerank(cls[0], icls)
    assert scores.shape == (len(images),)
    np.testing.assert_allclose(scores, ts, rtol=1e-4, atol=1e-5)
    # batch 1 gives the same as the same row of a batch (dynamic batch axis)
    r1, _ = bundle.embed_event_frames(frames[2])
    np.testing.assert_allclose(r1[0], retr[2], rtol=1e-5, atol=1e-6)


def test_done_export_is_skipped(tiny_models: Path, tiny_checkpoint: Path) -> None:
    before = (tiny_models / "model.json").stat().st_mtime_ns
    assert export_main(checkpoint=tiny_checkpoint, out=tiny_models) == tiny_models
    assert (tiny_models / "model.json").stat().st_mtime_ns == before


def test_existing_foreign_dir_is_refused(tmp_path: Path, tiny_checkpoint: Path) -> None:
    out = tmp_path / "models"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ModelError, match="overwrite"):
        export_main(checkpoint=tiny_checkpoint, out=out)
    assert (out / "notes.txt").read_text() == "mine"
    with pytest.raises(ModelError, match="does not exist"):
        export_main(checkpoint=tmp_path / "none.pt", out=tmp_path / "m2")
    for kw, words in (
        ({"calib_samples": -1}, "calibration"),
        ({"parity_queries": 0}, "parity"),
        ({"recall_queries": 0}, "recall"),
        ({"threads": 0}, "threads"),
    ):
        with pytest.raises(ModelError, match=words):
            export_main(checkpoint=tiny_checkpoint, out=tmp_path / "m3", **kw)
    assert not (tmp_path / "m3").exists()


def test_parity_failure_fails_the_export(
    tmp_path: Path, tiny_models: Path, tiny_checkpoint: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A reference that differs by more than the tolerance must fail and leave nothing.

    The dynamo export itself is replaced by a copy of the already exported graphs (to save
    its seconds); everything after it (model.json, real parity, cleanup) runs as usual."""
    import model_export.graphs as graphs

    def copy_graphs(net, out_dir, spec, metadata, opset=None):
        for name in FP32_FILES.values():
            shutil.copy(tiny_models / name, out_dir / name)
        return _meta(tiny_models)["opset"]

    real = checks.torch_embed

    def perturbed(branch, batch_size=16):
        run = real(branch, batch_size)
        return lambda x: tuple(a * 1.01 for a in run(x))

    monkeypatch.setattr(graphs, "export_graphs", copy_graphs)
    monkeypatch.setattr(checks, "torch_embed", perturbed)
    out = tmp_path / "models"
    with pytest.raises(ModelError, match="parity check .* failed: event_branch.retrieval"):
        export_main(checkpoint=tiny_checkpoint, out=out, parity_queries=4, parity_database=4)
    assert not out.exists()
    assert not list(tmp_path.iterdir()), "temporary directory left behind"
    monkeypatch.setattr(checks, "torch_embed", real)  # the same export passes without the fault
    assert export_main(checkpoint=tiny_checkpoint, out=out, parity_queries=4, parity_database=4)
    assert _meta(out)["parity"]["passed"]


def test_verify_passes_and_detects_corruption(tiny_models: Path, tmp_path: Path) -> None:
    rep = verify(tiny_models)
    assert rep["parity"]["passed"] and rep["inputs"]["source"] == "dataset"
    with pytest.raises(ModelError, match="threads"):
        verify(tiny_models, threads=0)
    broken = tmp_path / "m"
    shutil.copytree(tiny_models, broken)
    data = bytearray((broken / "image_branch.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (broken / "image_branch.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelError, match="image_branch.onnx: sha256"):
        verify(broken)


def test_cli_verify(tiny_models: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from evpr.cli import main as cli

    assert cli(["export", "--verify", str(tiny_models)]) == 0
    assert "fp32 parity: passed" in capsys.readouterr().out
    assert cli(["export", "--verify", str(tmp_path / "nothing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli(["export", "--out", str(tmp_path / "x")]) == 2


def test_killed_export_leaves_no_model_dir(tmp_path: Path, tiny_checkpoint: Path) -> None:
    """SIGKILL in the middle of an export: no MODEL_DIR; the next export cleans the leftovers."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "models"
    code = (
        "import os, sys, signal\n"
        "import model_export.graphs as g\n"
        "def slow(net, out_dir, *a, **k):\n"
        "    (out_dir / 'event_branch.onnx').write_bytes(b'partial')\n"
        "    print('exporting', flush=True)\n"
        "    signal.pause()\n"
        "g.export_graphs = slow\n"
        "from model_export.export import main\n"
        f"main(checkpoint={str(tiny_checkpoint)!r}, out={str(out)!r})\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "exporting"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    leftovers = list(tmp_path.glob("models.tmp-*"))
    assert not out.exists() and len(leftovers) == 1
    assert (leftovers[0] / "event_branch.onnx").is_file()
    from evpr.core.atomic import cleanup_stale  # what the next export runs first

    time.sleep(0.1)
    cleanup_stale(out)
    assert not list(tmp_path.glob("models.tmp-*"))
