"""Inference backends for the exported ONNX graphs: ONNX Runtime and OpenVINO (no torch).

Both read the same files ``evpr export`` writes. A *runtime* is a (backend, precision) pair:

=============  ==========================  =============================================
precision      graphs read                 compute
=============  ==========================  =============================================
``fp32``       ``*_branch.onnx``           float32 (both backends)
``bf16``       ``*_branch.onnx``           OpenVINO's bfloat16 inference precision hint,
                                           only where the CPU reports ``BF16`` in
                                           ``OPTIMIZATION_CAPABILITIES`` (AMX, AVX512_BF16)
``int8``       ``*_branch.int8.onnx``      the static QDQ graphs (ONNX Runtime's int8 kernels;
                                           OpenVINO turns the Q/DQ pairs into int8 kernels)
=============  ==========================  =============================================

OpenVINO is optional (``pip install 'evpr[openvino]'``); without it only ONNX Runtime runs.
A runner has ONNX Runtime's calling convention, ``run(output_names, feeds) -> list[array]``,
and is safe to call from several threads at once (OpenVINO: one infer request per thread).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import platform
import threading
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from evpr.core.errors import ModelError

log = logging.getLogger(__name__)

BACKENDS = ("onnxruntime", "openvino")
PRECISIONS = ("fp32", "bf16", "int8")
#: The exported graphs of a model directory, by role: float32 (``evpr export``) and the static
#: int8 QDQ ones (``evpr export --quantize``); the re-ranker has no int8 graph.
FP32_FILES = {
    "event": "event_branch.onnx",
    "image": "image_branch.onnx",
    "reranker": "reranker.onnx",
}
INT8_FILES = {"event": "event_branch.int8.onnx", "image": "image_branch.int8.onnx"}
#: Real preprocessed inputs of both branches saved by ``evpr export --dataset`` (the parity
#: inputs its runtime table was measured on), so that a load on another CPU checks every
#: runtime's descriptors on real inputs too: int8 kernels differ from CPU to CPU.
CHECK_INPUTS = "check_inputs.npz"
META_PREPROCESS = "evpr.preprocess"  # ONNX metadata_props key holding the preprocessing spec
_CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx_vnni", "amx_bf16", "amx_int8")


def graphs_of(precision: str) -> str:
    """Which exported graphs a precision reads: ``"int8"`` (QDQ graphs) or ``"fp32"``."""
    return "int8" if precision == "int8" else "fp32"


class Runner(Protocol):
    """One loaded graph: ``run(["retrieval", ...], {input_name: array}) -> [array, ...]``."""

    input_names: list[str]

    def run(self, outputs: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]: ...

    def metadata(self, key: str) -> str | None: ...


@functools.cache
def openvino_version() -> str | None:
    """The installed OpenVINO's version, or None when it is not installed (or broken)."""
    try:
        import openvino as ov

        return str(ov.__version__).split("-")[0]
    except ImportError:
        return None
    except Exception as exc:  # noqa: BLE001 - a broken install counts as absent
        log.warning("OpenVINO is installed but does not import (%s); using ONNX Runtime", exc)
        return None


@functools.cache
def _ov_core() -> Any:
    import openvino as ov

    return ov.Core()


@functools.cache
def openvino_capabilities() -> tuple[str, ...]:
    """OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of the CPU (``("FP32", "INT8", "BF16", ...)``);
    empty without OpenVINO."""
    if openvino_version() is None:
        return ()
    try:
        return tuple(str(c) for c in _ov_core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
    except Exception as exc:  # noqa: BLE001
        log.warning("OpenVINO reports no CPU capabilities (%s)", exc)
        return ()


def available_precisions(backend: str) -> tuple[str, ...]:
    """The precisions ``backend`` can run on this CPU (empty when it is not installed)."""
    if backend == "onnxruntime":
        return ("fp32", "int8")
    if backend == "openvino":
        if openvino_version() is None:
            return ()
        caps = openvino_capabilities()
        return ("fp32", "int8", "bf16") if "BF16" in caps else ("fp32", "int8")
    raise ModelError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


@functools.cache
def cpu_fingerprint() -> dict[str, Any]:
    """What makes a latency measurement hold elsewhere: CPU model, cores, SIMD flags, versions."""
    name, flags = platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    import onnxruntime as ort

    return {
        "cpu": name,
        "cores": os.cpu_count(),
        "flags": [f for f in _CPU_FLAGS if f in flags],
        "onnxruntime": ort.__version__,
        "openvino": openvino_version(),
    }


class OrtRunner:
    """An ONNX Runtime session (thread-safe by ONNX Runtime's design)."""

    backend = "onnxruntime"

    def __init__(self, path: Path, threads: int | None, providers: list[str]) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.inter_op_num_threads = 1
        if threads:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
        except Exception as exc:  # onnxruntime raises its own (non-public) exception types
            raise ModelError(f"ONNX Runtime cannot load {path}: {exc}") from exc
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.providers = self.session.get_providers()

    def run(self, outputs: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(outputs, feeds)

    def metadata(self, key: str) -> str | None:
        return self.session.get_modelmeta().custom_metadata_map.get(key)


class OpenVinoRunner:
    """A graph compiled by OpenVINO for the CPU, latency-tuned (one stream).

    Args:
        path: an exported ONNX graph.
        threads: inference threads (None: OpenVINO's default, all cores).
        precision: ``fp32``/``int8`` (float32 hint; QDQ graphs run int8) or ``bf16``.
    """

    backend = "openvino"

    def __init__(self, path: Path, threads: int | None, precision: str) -> None:
        if openvino_version() is None:
            raise ModelError("OpenVINO is not installed (pip install 'evpr[openvino]')")
        if precision == "bf16" and "BF16" not in openvino_capabilities():
            raise ModelError("this CPU has no bf16 support (OpenVINO OPTIMIZATION_CAPABILITIES)")
        config: dict[str, Any] = {
            "PERFORMANCE_HINT": "LATENCY",
            "NUM_STREAMS": 1,
            "INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32",
        }
        if threads:
            config["INFERENCE_NUM_THREADS"] = int(threads)
        core = _ov_core()
        try:
            self.model = core.read_model(str(path))
            self.compiled = core.compile_model(self.model, "CPU", config)
        except Exception as exc:  # noqa: BLE001 - OpenVINO raises RuntimeError subclasses
            raise ModelError(f"OpenVINO cannot load {path}: {exc}") from exc
        self.input_names = [i.get_any_name() for i in self.compiled.inputs]
        self._outputs = {o.get_any_name(): o for o in self.compiled.outputs}
        self._local = threading.local()
        self.providers = ["OpenVINO CPU"]

    def _request(self) -> Any:
        req = getattr(self._local, "request", None)
        if req is None:
            req = self._local.request = self.compiled.create_infer_request()
        return req

    def run(self, outputs: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        try:
            res = self._request().infer(feeds)
        except Exception as exc:  # noqa: BLE001
            raise ModelError(f"OpenVINO inference failed: {exc}") from exc
        return [np.asarray(res[self._outputs[name]]) for name in outputs]

    def metadata(self, key: str) -> str | None:
        if not self.model.has_rt_info(["framework", key]):
            return None
        return str(self.model.get_rt_info(["framework", key]).astype(str))


def open_runner(
    path: Path, backend: str, precision: str, threads: int | None, providers: list[str]
) -> Runner:
    """Load ``path`` on ``backend`` (``providers``: ONNX Runtime's execution providers)."""
    if backend == "onnxruntime":
        if precision == "bf16":
            raise ModelError("bf16 runs on OpenVINO only (--backend openvino)")
        return OrtRunner(path, threads, providers)
    if backend == "openvino":
        return OpenVinoRunner(path, threads, precision)
    raise ModelError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


def check_embedded_spec(runner: Runner, path: Path, spec: dict[str, Any]) -> None:
    """ModelError when the preprocessing in the graph's metadata differs from model.json's."""
    embedded = runner.metadata(META_PREPROCESS)
    if embedded is not None and json.loads(embedded) != spec:
        raise ModelError(f"{path}: preprocessing in the ONNX metadata differs from model.json")
