"""int8 QDQ quantisation of the tiny export: files, parity and Recall@1 report, serving default."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from evpr.core.errors import ModelError
from evpr.core.hashing import sha256_file
from evpr.runtime.models import INT8_FILES, INT8_MAX_RECALL_DROP, ModelBundle
from evpr.runtime.selection import MIN_COSINE
from model_export.export import main as export_main


@pytest.fixture(scope="module")
def int8_models(tiny_models: Path, tiny_checkpoint: Path, tiny_dataset: Path, tmp_path_factory):
    """A copy of ``tiny_models`` with the int8 graphs added (the export's incremental path)."""
    out = tmp_path_factory.mktemp("int8") / "models"
    shutil.copytree(tiny_models, out)
    return export_main(
        checkpoint=tiny_checkpoint, out=out, dataset=tiny_dataset, quantize=True, calib_samples=16
    )


def test_int8_files_and_report(int8_models: Path) -> None:
    meta = json.loads((int8_models / "model.json").read_text())
    assert meta["quantized"] is True
    for name in INT8_FILES.values():
        assert meta["files"][name] == sha256_file(int8_models / name)
        model = onnx.load(str(int8_models / name))
        ops = {n.op_type for n in model.graph.node}
        assert {"QuantizeLinear", "DequantizeLinear"} <= ops
        props = {p.key: p.value for p in model.metadata_props}
        assert json.loads(props["evpr.preprocess"]) == meta["preprocess"]
    q = meta["quantization"]
    assert q["calibration_split"] == "train"
    for g in q["graphs"].values():
        assert g["per_channel"] is True and g["format"] == "QDQ" and g["calibration_samples"] > 0
    # parity against torch is reported (not enforced) for every output
    for branch in ("event_branch", "image_branch"):
        for out in ("retrieval", "classification"):
            rep = q["parity"][branch][out]
            assert 0 < rep["max_rel"] < 1 and rep["min_cosine"] > 0.9
    assert 0 <= q["parity"]["ranking"]["mean_overlap"] <= 1
    r = q["recall_at_1"]
    assert 0 <= r["fp32"] <= 1 and 0 <= r["int8"] <= 1 and r["radius_m"] == 35.0
    assert r["drop"] == pytest.approx(r["fp32"] - r["int8"])
    assert r["n_queries"] > 0
    # every runtime this CPU runs is measured; Recall@1 gates it; the fastest admitted serves
    rows = {f"{row['backend']}/{row['precision']}": row for row in meta["runtime"]["candidates"]}
    assert {"onnxruntime/fp32", "onnxruntime/int8"} <= set(rows)
    assert rows["onnxruntime/int8"]["recall_at_1"] == pytest.approx(r["int8"], abs=1e-4)
    for key, row in rows.items():
        assert row["event_ms"] > 0 and row["image_ms_per_image"] > 0
        if key != "onnxruntime/fp32":
            close = row["inputs"] != "dataset" or row["min_cosine"] >= MIN_COSINE
            assert row["admitted"] == (row["recall_drop"] < INT8_MAX_RECALL_DROP and close), row
    choice = meta["runtime"]["choice"]
    assert rows[f"{choice['backend']}/{choice['precision']}"]["admitted"]
    fastest = min(row["event_ms"] for row in rows.values() if row["admitted"])
    assert rows[f"{choice['backend']}/{choice['precision']}"]["event_ms"] <= fastest * 1.10
    assert meta["serving_precision"] == choice["precision"]


def test_bundle_serves_the_documented_default(int8_models: Path, tiny_dataset: Path) -> None:
    from model_export.inputs import dataset_inputs

    meta = json.loads((int8_models / "model.json").read_text())
    auto = ModelBundle.load(int8_models)  # same CPU and threads as the export: its choice
    assert auto.precision == meta["serving_precision"]
    assert auto.backend == meta["serving_backend"]
    assert auto.selection["how"] == "recorded at export on this CPU"
    fp32 = ModelBundle.load(int8_models, precision="fp32")
    int8 = ModelBundle.load(int8_models, precision="int8")
    assert int8.identity["files"].keys() >= set(INT8_FILES.values())
    frames = dataset_inputs(tiny_dataset, meta["preprocess"], "event", None, "test", 6).frames
    a, _ = fp32.embed_event_frames(np.stack(frames))
    b, _ = int8.embed_event_frames(np.stack(frames))
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cos.min() > 0.9 and not np.allclose(a, b, rtol=0, atol=1e-6)  # int8, yet close


def test_int8_refused_when_not_quantized(
    tiny_models: Path, tiny_checkpoint: Path, tmp_path: Path
) -> None:
    with pytest.raises(ModelError, match="no int8 graphs"):
        ModelBundle.load(tiny_models, precision="int8")
    with pytest.raises(ModelError, match="--dataset"):
        export_main(checkpoint=tiny_checkpoint, out=tmp_path / "m", quantize=True)
