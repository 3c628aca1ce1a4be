"""int8 static quantisation of the two branch graphs (ONNX Runtime, QDQ format).

Weights int8 per output channel (``per_channel=True``), activations int8, scales calibrated
(MinMax) on real preprocessed inputs of the dataset's ``train`` split, so the test split used
for parity and Recall@1 stays unseen. Only Conv and Gemm nodes are quantised: they carry the cost
(VGG16's convolutions, the classification FC). NetVLAD stays float: its soft-assignment conv
(weights named ``*netvlad*``), the aggregation MatMul and the normalisations are cheap and
sensitive (on the tiny test model, quantising them dropped the minimum cosine of the image
descriptors to PyTorch from 0.999 to 0.91). The reranker is not quantised.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.errors import ModelError

log = logging.getLogger(__name__)

OP_TYPES = ("Conv", "Gemm")
EXCLUDE = ("netvlad",)  # nodes with an input (weight) name containing one of these stay float


def _reader(input_name: str, batches: Iterable[np.ndarray]):
    from onnxruntime.quantization import CalibrationDataReader

    class Reader(CalibrationDataReader):
        """Feeds the calibration batches one by one."""

        def __init__(self) -> None:
            self._it: Iterator[np.ndarray] = iter(batches)
            self.count = 0

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            if x is None:
                return None
            self.count += len(x)
            return {input_name: np.ascontiguousarray(x, dtype=np.float32)}

    return Reader()


def quantize_graph(
    src: Path,
    dst: Path,
    input_name: str,
    batches: Iterable[np.ndarray],
    op_types: tuple[str, ...] = OP_TYPES,
    per_channel: bool = True,
    exclude: tuple[str, ...] = EXCLUDE,
) -> dict[str, Any]:
    """Write the int8 QDQ version of ``src`` to ``dst``, calibrated on ``batches``.

    Args:
        src: fp32 ONNX graph (its metadata_props are copied to ``dst``).
        dst: output path.
        input_name: the graph's input (``frame`` / ``image``).
        batches: float32 preprocessed input batches (B, C, H, W).

    Returns:
        ``{"calibration_samples", "seconds", "bytes", "op_types", "per_channel", ...}``.
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    t0 = time.perf_counter()
    pre = dst.with_name(dst.stem + ".pre.onnx")
    source = src
    try:  # shape inference + graph optimisation, as ONNX Runtime recommends before quantising
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        source = pre
    except Exception as exc:  # noqa: BLE001 - optional step; the plain graph quantises too
        log.warning("quantisation pre-processing of %s failed (%s); quantising as is", src, exc)
    graph = onnx.load(str(source), load_external_data=False).graph
    excluded = [
        n.name
        for n in graph.node
        if n.op_type in op_types and any(p in i for i in n.input for p in exclude)
    ]
    reader = _reader(input_name, batches)
    try:
        quantize_static(
            str(source),
            str(dst),
            reader,
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(op_types),
            nodes_to_exclude=excluded,
            per_channel=per_channel,
            activation_type=QuantType.QInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
    except Exception as exc:  # noqa: BLE001 - report as a model error naming the graph
        raise ModelError(f"int8 quantisation of {src.name} failed: {exc}") from exc
    finally:
        pre.unlink(missing_ok=True)
    if reader.count == 0:
        raise ModelError(f"int8 quantisation of {src.name}: no calibration inputs")
    # carry the fp32 graph's metadata (preprocessing spec, ...) over to the int8 graph
    fp32 = onnx.load(str(src), load_external_data=False)
    q = onnx.load(str(dst))
    have = {p.key for p in q.metadata_props}
    for p in fp32.metadata_props:
        if p.key not in have:
            q.metadata_props.add(key=p.key, value=p.value)
    q.metadata_props.add(key="evpr.quantization", value="int8 static QDQ, per-channel weights")
    onnx.save(q, str(dst))
    return {
        "calibration_samples": int(reader.count),
        "seconds": round(time.perf_counter() - t0, 2),
        "bytes": dst.stat().st_size,
        "fp32_bytes": src.stat().st_size,
        "format": "QDQ",
        "activations": "int8 (asymmetric, MinMax)",
        "weights": "int8 (symmetric)",
        "per_channel": per_channel,
        "op_types": list(op_types),
        "excluded_nodes": excluded,
    }
