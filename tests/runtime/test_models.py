"""ModelBundle: loading, shapes, hash checks, refusal of broken model directories.
The torch-free import check runs in a subprocess."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evpr.core.errors import ModelError
from evpr.core.hashing import check_files, sha256_file, sha256_json
from evpr.runtime.models import (
    ModelBundle,
    resolve_providers,
)

REPO = Path(__file__).resolve().parents[2]


def test_runtime_does_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import evpr.runtime, evpr.runtime.models, evpr.core.hashing, evpr.runtime.selection\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'model_export')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.fixture()
def model_copy(tiny_models: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "models"
    shutil.copytree(tiny_models, dst)
    return dst


def test_bundle_shapes_and_identity(tiny_models: Path) -> None:
    meta = json.loads((tiny_models / "model.json").read_text())
    b = ModelBundle.load(tiny_models, threads=1, providers="cpu")
    assert b.spec == meta["preprocess"] and b.precision == "fp32"
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 260, 346), dtype=np.uint8)  # any size: resized per spec
    retr, cls = b.embed_event_frames(frames)
    assert retr.shape == (3, meta["retrieval_dim"]) and cls.shape == (3, meta["cls_dim"])
    assert retr.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(retr, axis=1), 1.0, atol=1e-4)
    images = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(2)]
    iretr, icls = b.embed_images(images)
    assert iretr.shape == (2, meta["retrieval_dim"]) and icls.shape == (2, meta["cls_dim"])
    scores = b.rerank(cls[0], np.concatenate([icls, cls]))
    assert scores.shape == (5,) and np.isfinite(scores).all()
    batched = b.rerank(cls[:2], np.stack([icls, icls]))
    assert batched.shape == (2, 2)
    np.testing.assert_allclose(batched[0], scores[:2], rtol=1e-5, atol=1e-6)
    assert b.rerank(cls[0], np.zeros((0, meta["cls_dim"]), np.float32)).shape == (0,)
    with pytest.raises(ModelError, match="cls_dim"):
        b.rerank(cls[0, :-1], icls[:, :-1])
    ident = b.identity
    assert ident["preset"] == "tiny" and ident["precision"] == "fp32"
    assert ident["files"]["event_branch.onnx"] == meta["files"]["event_branch.onnx"]
    assert ident["model_json_sha256"] == sha256_file(tiny_models / "model.json")
    assert b.providers == ["CPUExecutionProvider"]


@pytest.mark.parametrize("name", ["event_branch.onnx", "reranker.onnx"])
def test_corrupt_onnx_is_refused(model_copy: Path, name: str) -> None:
    data = bytearray((model_copy / name).read_bytes())
    data[100] ^= 0x01
    (model_copy / name).write_bytes(bytes(data))
    with pytest.raises(ModelError, match=f"{name}: sha256 .* != expected"):
        ModelBundle.load(model_copy)


def test_missing_onnx_is_refused(model_copy: Path) -> None:
    (model_copy / "image_branch.onnx").unlink()
    with pytest.raises(ModelError, match="image_branch.onnx: missing"):
        ModelBundle.load(model_copy)


def test_garbage_onnx_with_matching_hash_is_refused(model_copy: Path) -> None:
    """Even a hash-consistent file must be a loadable graph."""
    (model_copy / "reranker.onnx").write_bytes(b"not an onnx graph")
    meta = json.loads((model_copy / "model.json").read_text())
    meta["files"]["reranker.onnx"] = sha256_file(model_copy / "reranker.onnx")
    (model_copy / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="ONNX Runtime cannot load .*reranker.onnx"):
        ModelBundle.load(model_copy)


def test_preprocess_mismatch_is_refused(model_copy: Path) -> None:
    meta = json.loads((model_copy / "model.json").read_text())
    meta["preprocess"]["image"]["mean"] = [0.5, 0.5, 0.5]
    (model_copy / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="preprocessing in the ONNX metadata differs"):
        ModelBundle.load(model_copy)


@pytest.mark.parametrize(
    "content, match",
    [
        (None, "model.json is missing"),
        ("{not json", "not valid JSON"),
        ('{"format": "something-else"}', "expected 'evpr-models/1'"),
        ('{"format": "evpr-models/1", "files": {}}', "required field 'preprocess'"),
    ],
)
def test_bad_model_json_is_refused(model_copy: Path, content: str | None, match: str) -> None:
    if content is None:
        (model_copy / "model.json").unlink()
    else:
        (model_copy / "model.json").write_text(content)
    with pytest.raises(ModelError, match=match):
        ModelBundle.load(model_copy)
    with pytest.raises(ModelError, match="does not exist"):
        ModelBundle.load(model_copy / "nope")


def test_resolve_providers() -> None:
    import onnxruntime as ort

    has_cuda = "CUDAExecutionProvider" in ort.get_available_providers()
    assert resolve_providers(None) == ["CPUExecutionProvider"]
    assert resolve_providers("cpu") == ["CPUExecutionProvider"]
    want = (
        ["CUDAExecutionProvider", "CPUExecutionProvider"] if has_cuda else ["CPUExecutionProvider"]
    )
    assert resolve_providers("cuda") == want
    assert resolve_providers(["auto"]) == want


def test_hashing_helpers(tmp_path: Path) -> None:
    (tmp_path / "a").write_bytes(b"abc")
    sha = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert sha256_file(tmp_path / "a", chunk_size=1) == sha
    assert check_files(tmp_path, {"a": sha}) == {}
    probs = check_files(tmp_path, {"a": "0" * 64, "b": sha})
    assert probs["b"] == "missing" and probs["a"].startswith("sha256 ba7816bf8f01")
    assert sha256_json({"b": 1, "a": [1, 2]}) == sha256_json({"a": [1, 2], "b": 1})
