"""Runtime selection: the gate, the choice, OpenVINO parity, the fallback without OpenVINO or
bf16, and re-measurement on another CPU."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import evpr.runtime.backends as backends
from evpr.core.errors import ModelError
from evpr.runtime import selection
from evpr.runtime.models import ModelBundle
from evpr.runtime.selection import (
    MAX_RECALL_DROP,
    Runtime,
    admit,
    choose,
    runtimes_here,
)

REPO = Path(__file__).resolve().parents[2]
HAS_OPENVINO = backends.openvino_version() is not None


def _row(backend, precision, ms, **kw):
    return {"backend": backend, "precision": precision, "event_ms": ms, **kw}


@pytest.mark.parametrize(
    ("row", "ok"),
    [
        (_row("onnxruntime", "fp32", 9.0), True),  # the reference always passes
        (_row("onnxruntime", "int8", 1.0, recall_drop=0.0), True),
        (_row("onnxruntime", "int8", 1.0, recall_drop=-0.05), True),  # a gain is fine
        (_row("onnxruntime", "int8", 1.0, recall_drop=MAX_RECALL_DROP), False),
        (_row("openvino", "int8", 1.0, max_rel=1e-6), False),  # int8 needs a measured Recall@1
        (_row("openvino", "bf16", 1.0, max_rel=2e-3), True),  # fp32 graphs, close: passes
        (_row("openvino", "bf16", 1.0, max_rel=0.05), False),
        (_row("openvino", "bf16", 1.0, max_rel=0.05, recall_drop=0.001), True),
        # a broken runtime whose small recall set missed it: its descriptors on real inputs
        (_row("openvino", "int8", 1.0, recall_drop=0.0, inputs="dataset", min_cosine=0.1), False),
        (_row("openvino", "int8", 1.0, recall_drop=0.0, inputs="synthetic", min_cosine=0.1), True),
    ],
)
def test_gate(row, ok) -> None:
    passed, why = admit(row)
    assert passed is ok and why


def test_choose_fastest_admitted_with_ties_by_preference() -> None:
    rows = [
        _row("onnxruntime", "fp32", 10.0, admitted=True),
        _row("openvino", "fp32", 9.8, admitted=True),  # within 10 %: a tie, the reference wins
        _row("onnxruntime", "int8", 2.0, admitted=False),  # fastest, but gated out
    ]
    assert choose(rows) == Runtime("onnxruntime", "fp32")
    rows.append(_row("openvino", "bf16", 5.0, admitted=True))
    assert choose(rows) == Runtime("openvino", "bf16")
    # nothing admitted (the reference filtered out): first in preference order, no error
    gated = [
        _row("openvino", "int8", 1.0, admitted=False),
        _row("onnxruntime", "int8", 3.0, admitted=False),
    ]
    assert choose(gated) == Runtime("onnxruntime", "int8")


def test_without_openvino_auto_falls_back_to_onnxruntime(tiny_models, monkeypatch) -> None:
    monkeypatch.setattr(backends, "openvino_version", lambda: None)
    meta = json.loads((tiny_models / "model.json").read_text())
    assert runtimes_here(meta, tiny_models) == [Runtime("onnxruntime", "fp32")]
    b = ModelBundle.load(tiny_models)
    assert b.runtime == Runtime("onnxruntime", "fp32") and b.identity["backend"] == "onnxruntime"
    with pytest.raises(ModelError, match="openvino/auto is not available here"):
        ModelBundle.load(tiny_models, backend="openvino")
    with pytest.raises(ModelError, match="bf16 is not available"):
        ModelBundle.load(tiny_models, precision="bf16")


def test_runtime_loads_with_openvino_hidden(tiny_models) -> None:
    """A real interpreter where ``import openvino`` fails: the models load on ONNX Runtime."""
    code = (
        "import sys; sys.modules['openvino'] = None\n"
        "from evpr.runtime.models import ModelBundle\n"
        f"b = ModelBundle.load({str(tiny_models)!r})\n"
        "print(b.runtime.key)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "onnxruntime/fp32"


def test_bf16_only_where_the_cpu_reports_it(monkeypatch) -> None:
    monkeypatch.setattr(backends, "openvino_version", lambda: "2026.0")
    monkeypatch.setattr(backends, "openvino_capabilities", lambda: ("FP32", "INT8"))
    assert "bf16" not in backends.available_precisions("openvino")
    monkeypatch.setattr(backends, "openvino_capabilities", lambda: ("FP32", "INT8", "BF16"))
    assert "bf16" in backends.available_precisions("openvino")
    assert backends.available_precisions("onnxruntime") == ("fp32", "int8")
    with pytest.raises(ModelError, match="backend must be"):
        backends.available_precisions("tensorrt")


def test_another_cpu_re_measures_at_load(tiny_models, tmp_path) -> None:
    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    meta = json.loads((models / "model.json").read_text())
    assert meta["runtime"]["machine"]["cpu"] == backends.cpu_fingerprint()
    meta["runtime"]["machine"]["cpu"] = {**meta["runtime"]["machine"]["cpu"], "cpu": "elsewhere"}
    (models / "model.json").write_text(json.dumps(meta))
    b = ModelBundle.load(models)
    assert b.selection["how"] == ("measured at load" if HAS_OPENVINO else "only one available")
    if HAS_OPENVINO:
        rows = b.selection["candidates"]
        assert {r["backend"] for r in rows} == {"onnxruntime", "openvino"}
        assert all(r["event_ms"] > 0 and "admitted" in r for r in rows)
        assert b.runtime in {Runtime.parse(r) for r in rows if r["admitted"]}
    with pytest.raises(ModelError, match="precision must be"):
        ModelBundle.load(models, precision="fp16")


@pytest.mark.skipif(not HAS_OPENVINO, reason="OpenVINO not installed")
def test_openvino_matches_onnxruntime(tiny_models) -> None:
    ort_b = ModelBundle.load(tiny_models, backend="onnxruntime", precision="fp32")
    ov_b = ModelBundle.load(tiny_models, backend="openvino", precision="fp32", threads=1)
    assert ov_b.identity["backend"] == "openvino" and ov_b.sessions["event"].backend == "openvino"
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 260, 346), dtype=np.uint8)
    images = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(5)]
    for a, b in zip(
        [*ort_b.embed_event_frames(frames), *ort_b.embed_images(images)],
        [*ov_b.embed_event_frames(frames), *ov_b.embed_images(images)],
        strict=True,
    ):
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-4 * np.abs(a).max())
    # several threads at once: one infer request per thread, the same answers
    from concurrent.futures import ThreadPoolExecutor

    want = ov_b.embed_event_frames(frames)[0]
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda _: ov_b.embed_event_frames(frames)[0], range(8)))
    for o in outs:
        np.testing.assert_array_equal(o, want)


@pytest.mark.skipif(not HAS_OPENVINO, reason="one runtime only: nothing is measured")
def test_a_reload_reuses_the_measurement(tiny_models, tmp_path, monkeypatch) -> None:
    """The second load of the same models on the same CPU and threads (a reload) takes the
    first load's measurement instead of measuring again."""
    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    meta = json.loads((models / "model.json").read_text())
    meta["runtime"]["machine"]["threads"] = 7  # recorded with other threads: measured at load
    (models / "model.json").write_text(json.dumps(meta))
    first = ModelBundle.load(models, threads=3)
    assert first.selection["how"] == "measured at load"
    calls = []
    monkeypatch.setattr(selection, "measure", lambda *a, **k: calls.append(a) or [])
    again = ModelBundle.load(models, threads=3)
    assert again.selection["how"] == "measured at load (earlier in this process)" and not calls
    assert again.selection["candidates"] == first.selection["candidates"]
    assert again.runtime == first.runtime


def test_export_saves_its_real_check_inputs(tiny_models) -> None:
    meta = json.loads((tiny_models / "model.json").read_text())
    assert backends.CHECK_INPUTS in meta["files"]
    ev, im, kind = selection.check_inputs(tiny_models, meta)
    spec = meta["preprocess"]
    assert kind == "dataset" and ev.dtype == im.dtype == np.float32
    assert ev.shape[1:] == (1, spec["event"]["height"], spec["event"]["width"])
    assert im.shape[1:] == (3, spec["image"]["height"], spec["image"]["width"])
    assert 1 <= len(ev) <= 8 and 1 <= len(im) <= 8
    assert np.abs(ev).max() > 0  # real frames, not zeros


def _elsewhere(models: Path) -> dict:
    meta = json.loads((models / "model.json").read_text())
    meta["runtime"]["machine"]["cpu"] = {**meta["runtime"]["machine"]["cpu"], "cpu": "elsewhere"}
    (models / "model.json").write_text(json.dumps(meta))
    return meta


@pytest.mark.skipif(not HAS_OPENVINO, reason="one runtime only: nothing is measured")
def test_another_cpu_gates_a_runtime_broken_there_on_real_inputs(
    tiny_models, tmp_path, monkeypatch
) -> None:
    """A runtime whose Recall@1 passed on the export's CPU but whose kernels break the
    descriptors on this one (as OpenVINO int8 did without VNNI) is gated out at load: the
    load measures on the export's real inputs and holds them to the cosine."""
    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    meta = _elsewhere(models)
    recorded = [r for r in meta["runtime"]["candidates"] if r["backend"] == "openvino"]
    assert any(r.get("recall_drop") is not None for r in recorded)
    real_open = selection.open_runner

    class Broken:
        def __init__(self, runner):
            self.runner, self.input_names = runner, runner.input_names

        def run(self, outputs, feeds):
            return [x[:, ::-1].copy() for x in self.runner.run(outputs, feeds)]

    def open_runner(path, backend, precision, threads, providers):
        runner = real_open(path, backend, precision, threads, providers)
        return Broken(runner) if backend == "openvino" else runner

    monkeypatch.setattr(selection, "open_runner", open_runner)
    selection._MEASURED.clear()
    b = ModelBundle.load(models)
    rows = {f"{r['backend']}/{r['precision']}": r for r in b.selection["candidates"]}
    assert all(r["inputs"] == "dataset" for r in rows.values())
    for key, r in rows.items():
        if key.startswith("openvino/"):
            assert not r["admitted"] and "cosine" in r["reason"], r
    assert b.runtime.backend == "onnxruntime"


def test_unusable_check_inputs_fall_back_to_random_ones(tiny_models, tmp_path, caplog) -> None:
    from evpr.core.hashing import sha256_file

    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    meta = json.loads((models / "model.json").read_text())
    path = models / backends.CHECK_INPUTS
    spec = meta["preprocess"]["event"]
    path.write_bytes(path.read_bytes()[:100])  # truncated: its sha256 no longer matches
    ev, _, kind = selection.check_inputs(models, meta)
    assert kind == "synthetic" and "unusable" in caplog.text and "sha256" in caplog.text
    assert ev.shape[2:] == (spec["height"], spec["width"])
    np.savez_compressed(path, event=np.zeros((2, 1, 4, 4), np.float32))  # listed, wrong shapes
    meta["files"][backends.CHECK_INPUTS] = sha256_file(path)
    caplog.clear()
    assert selection.check_inputs(models, meta)[2] == "synthetic" and "unusable" in caplog.text
    del meta["files"][backends.CHECK_INPUTS]  # an export from before they were saved
    assert selection.check_inputs(models, meta)[2] == "synthetic"
