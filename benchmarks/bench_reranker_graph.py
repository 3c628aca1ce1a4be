"""The reranker graph in ONNX Runtime: with the CBP's FFTs (ONNX ``DFT``) or folded into matrices.

One reranker (a checkpoint's, or a freshly initialised ``--preset`` one: the weights do not
change the speed) is exported twice in this run: as the FFT module itself (``rfft``/``irfft`` ->
``DFT`` nodes, what ``evpr export`` wrote before) and as :class:`evpr.learning.model.cbp.DenseReranker`
(what it writes now). Both are timed alternately, one query against K candidates (batch 1, the
service's call), medians of ``--runs``; the table gives both times, their ratio and the largest
logit difference between the two graphs.

    .venv/bin/python benchmarks/bench_reranker_graph.py [--checkpoint demo/run/best.pt]
        [--preset lite] [--depths 1,5,10,20,30,60] [--runs 300] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--preset", default="lite", help="without --checkpoint (random weights)")
    ap.add_argument("--depths", default="1,5,10,20,30,60")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads")
    args = ap.parse_args(argv)

    import onnxruntime as ort
    import torch
    from torch import nn

    from evpr.learning.model import CrossModalNet, get_preset, load_checkpoint
    from evpr.learning.model.cbp import DenseReranker
    from model_export.graphs import _export

    if args.checkpoint is not None:
        net, _ = load_checkpoint(args.checkpoint, torch.device("cpu"))
        source = str(args.checkpoint)
    else:
        net = CrossModalNet(get_preset(args.preset))
        source = f"{args.preset} preset, random weights"
    reranker = net.reranker.eval()
    f = int(net.config.cls_dim)

    class Graph(nn.Module):
        def __init__(self, module: nn.Module):
            super().__init__()
            self.module = module

        def forward(self, q: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            return self.module(q, c).float()

    sessions = {}
    with tempfile.TemporaryDirectory(prefix="bench-reranker-") as tmp:
        for name, module in (("fft", reranker), ("dense", DenseReranker(reranker).eval())):
            path = Path(tmp) / f"{name}.onnx"
            batch, k = torch.export.Dim("batch"), torch.export.Dim("k")
            _export(
                Graph(module),
                (torch.randn(2, f), torch.randn(2, 3, f)),
                path,
                ["query", "candidates"],
                ["scores"],
                ({0: batch}, {0: batch, 1: k}),
                None,
                {},
            )
            so = ort.SessionOptions()
            so.intra_op_num_threads = args.threads
            sessions[name] = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    print(
        f"reranker of {source}: features {f}, sketch {reranker.cbp.out_dim}; ONNX Runtime "
        f"{ort.__version__}, {args.threads} thread(s); {os.cpu_count()} CPUs (load average "
        f"{os.getloadavg()[0]:.1f}); {args.runs} runs each, alternating\n"
    )
    print("| candidates K | FFT graph (DFT) ms | dense graph ms | speed-up | max logit diff |")
    print("|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(0)
    for depth in (int(v) for v in args.depths.split(",")):
        q = rng.standard_normal((1, f)).astype(np.float32)
        c = rng.standard_normal((1, depth, f)).astype(np.float32)
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        c /= np.linalg.norm(c, axis=-1, keepdims=True)
        feed = {"query": q, "candidates": c}
        out = {n: s.run(None, feed)[0] for n, s in sessions.items()}
        for _ in range(20):  # warm-up
            for s in sessions.values():
                s.run(None, feed)
        times: dict[str, list[float]] = {n: [] for n in sessions}
        for _ in range(args.runs):
            for n, s in sessions.items():
                t0 = time.perf_counter()
                s.run(None, feed)
                times[n].append((time.perf_counter() - t0) * 1e3)
        a, b = statistics.median(times["fft"]), statistics.median(times["dense"])
        diff = float(np.abs(out["fft"] - out["dense"]).max())
        print(f"| {depth} | {a:.3f} | {b:.3f} | {a / b:.1f}x | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
