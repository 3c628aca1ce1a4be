"""torch -> ONNX for the three graphs, with the torch.onnx dynamo exporter.

The branches go through the dynamo exporter (``torch.onnx.export(..., dynamo=True)``). The
reranker is exported as :class:`evpr.learning.model.cbp.DenseReranker`: the compact bilinear pooling's
``rfft`` / ``irfft`` folded into the Count Sketch and the MLP's first layer, so its graph has no
``DFT`` node (ONNX Runtime's DFT kernel made the ``lite`` reranker 5-10x slower at 5-60
candidates). It is the same function up to float32 rounding, which the export's parity check
verifies against the FFT module. Batch axes (and the reranker's K) are dynamic.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import nn

log = logging.getLogger(__name__)


class _BranchGraph(nn.Module):
    """``input (B,C,H,W) -> (retrieval (B,Dr), classification (B,F))`` of one branch."""

    def __init__(self, branch: nn.Module):
        super().__init__()
        self.branch = branch

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        retr, cls = self.branch(x)
        return retr.float(), cls.float()


class _RerankerGraph(nn.Module):
    """``query (B,F), candidates (B,K,F) -> scores (B,K)`` (logits), FFT-free
    (:class:`evpr.learning.model.cbp.DenseReranker`)."""

    def __init__(self, reranker: nn.Module):
        super().__init__()
        from evpr.learning.model.cbp import DenseReranker, Reranker

        self.reranker = DenseReranker(reranker) if isinstance(reranker, Reranker) else reranker

    def forward(self, query: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
        return self.reranker(query, candidates).float()


_NOISY_LOGGERS = ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript", "onnx_ir")


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's progress prints, warnings and INFO logs (kept at debug level)."""
    saved = {n: logging.getLogger(n).level for n in _NOISY_LOGGERS}
    for n in _NOISY_LOGGERS:
        logging.getLogger(n).setLevel(logging.ERROR)
    buf = io.StringIO()
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(buf):
            warnings.simplefilter("ignore")
            yield
    finally:
        for n, level in saved.items():
            logging.getLogger(n).setLevel(level)
        if buf.getvalue().strip():
            log.debug("exporter output:\n%s", buf.getvalue().strip())


def _export(
    module: nn.Module,
    args: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_names: list[str],
    dynamic_shapes: tuple[dict[int, Any], ...],
    opset: int | None,
    metadata: dict[str, str],
) -> int:
    """Export ``module`` to ``path`` (one self-contained file); returns the ONNX opset used."""
    with _quiet():
        program = torch.onnx.export(
            module.eval(),
            args,
            None,
            dynamo=True,
            input_names=input_names,
            output_names=output_names,
            dynamic_shapes=dynamic_shapes,
            opset_version=opset,
            optimize=True,
            verbose=False,
        )
    for key, value in metadata.items():
        program.model.metadata_props[key] = value
    program.save(str(path), external_data=False)
    return int(program.model.opset_imports.get("", 0))


def export_graphs(
    net: nn.Module,
    out_dir: Path,
    spec: dict[str, Any],
    metadata: dict[str, str],
    opset: int | None = None,
) -> int:
    """Write ``event_branch.onnx``, ``image_branch.onnx`` and ``reranker.onnx`` into ``out_dir``.

    Args:
        net: a :class:`evpr.learning.model.network.CrossModalNet` in eval mode, on CPU.
        spec: the preprocessing spec (gives the example input sizes).
        metadata: ONNX ``metadata_props`` for every graph (the preprocessing spec among them).
        opset: ONNX opset; None lets the exporter choose.

    Returns:
        The opset of the exported graphs.
    """
    net = net.cpu().eval()
    w, h = int(spec["event"]["width"]), int(spec["event"]["height"])
    iw, ih = int(spec["image"]["width"]), int(spec["image"]["height"])
    ev_ch = int(net.event_branch.in_channels)
    im_ch = int(net.image_branch.in_channels)
    batch = torch.export.Dim("batch", min=1, max=65536)
    k = torch.export.Dim("k", min=1, max=65536)
    opsets = []
    roles = [
        ("event_branch", net.event_branch, "frame", torch.randn(2, ev_ch, h, w)),
        ("image_branch", net.image_branch, "image", torch.randn(2, im_ch, ih, iw)),
    ]
    for role, branch, name, example in roles:
        log.info("exporting %s (%s %s)", role, name, tuple(example.shape[1:]))
        opsets.append(
            _export(
                _BranchGraph(branch),
                (example,),
                out_dir / f"{role}.onnx",
                [name],
                ["retrieval", "classification"],
                ({0: batch},),
                opset,
                {**metadata, "evpr.role": role, "evpr.input": name},
            )
        )
    f = int(net.config.cls_dim)
    log.info("exporting reranker (query %d, candidates K x %d)", f, f)
    opsets.append(
        _export(
            _RerankerGraph(net.reranker),
            (torch.randn(2, f), torch.randn(2, 3, f)),
            out_dir / "reranker.onnx",
            ["query", "candidates"],
            ["scores"],
            ({0: batch}, {0: batch, 1: k}),
            opset,
            {**metadata, "evpr.role": "reranker"},
        )
    )
    return max(opsets)


def graph_metadata(meta: dict[str, Any]) -> dict[str, str]:
    """The ONNX metadata_props written into every graph (values are JSON strings)."""
    return {
        "evpr.format": meta["format"],
        "evpr.preprocess": json.dumps(meta["preprocess"], sort_keys=True),  # META_PREPROCESS
        "evpr.config": json.dumps(meta["config"], sort_keys=True),
        "evpr.modality": json.dumps(meta.get("modality") or {}, sort_keys=True),
        "evpr.checkpoint_sha256": meta["checkpoint"]["sha256"],
        "evpr.version": meta["evpr_version"],
    }
