"""Seconds per training iteration of each model preset on this machine.

One iteration is what :meth:`evpr.learning.training.loop.Trainer.train_step` computes: the query branch
over ``batch_size`` anchors, the database branch over their positives and ``n_neg`` mined
negatives each, ``L_triplet`` over the in-batch negatives + ``L_cls`` (CBP + MLP) and one
optimiser step (Adam). Inputs are random tensors of the preset's input size (data loading,
preprocessing and mining are not included; they are a few per cent of a step on CPU). Batch
sizes are the presets' training defaults (``evpr.learning.training.config.TRAIN_DEFAULTS``) unless
overridden.

    .venv/bin/python benchmarks/bench_train.py [--presets lite paper] [--iters 3] [--threads 1 2]
        [--device auto] [--precisions fp32 bf16]

``--precisions fp32 bf16`` times each step also under ``torch.autocast(dtype=torch.bfloat16)``
(CPU or CUDA), side by side in the same run, with the speed-up against fp32. Training's default
``amp="auto"`` autocasts on a CPU with native bf16 (AVX512_BF16 or AMX; the flags are printed),
where it won (``lite``: 1.69x on a 2-core AVX512_BF16 EPYC), and keeps fp32 elsewhere: on CPUs
without them bf16 matmuls are emulated and slower (0.14x on an AVX2-only EPYC).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from evpr.learning.model.config import get_preset
from evpr.learning.model.device import select_device
from evpr.learning.model.network import CrossModalNet
from evpr.learning.training.config import train_config
from evpr.learning.training.loop import make_optimizer
from evpr.learning.training.losses import classification_loss, triplet_loss


def bench(
    preset: str,
    iters: int,
    device: torch.device,
    batch: int | None,
    n_neg: int | None,
    precision: str = "fp32",
):
    tcfg = train_config(preset, batch_size=batch, n_neg=n_neg)
    cfg = get_preset(preset)
    torch.manual_seed(0)
    model = CrossModalNet(cfg).to(device).train()
    opt = make_optimizer(model, tcfg)
    b, n = tcfg.batch_size, tcfg.n_neg
    h, w = cfg.input_height, cfg.input_width
    xa = torch.randn(b, cfg.query_channels, h, w, device=device)
    xd = torch.randn(b * (1 + n), cfg.database_channels, h, w, device=device)
    mask = torch.ones(b, b * (1 + n), dtype=torch.bool, device=device)
    mask[:, :b] = ~torch.eye(b, dtype=torch.bool, device=device)
    neg_idx = (b + torch.arange(b * n, device=device)).reshape(b, n)

    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

    def step() -> None:
        with autocast:
            a_retr, a_cls = model.event_branch(xa)
            d_retr, d_cls = model.image_branch(xd)
            l_trip, _ = triplet_loss(a_retr, d_retr[:b], d_retr, mask, tcfg.margin)
            s_ap = model.reranker.pair(a_cls, d_cls[:b])
            s_an = model.reranker(a_cls, d_cls[neg_idx])
            loss = l_trip + classification_loss(s_ap, s_an)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()

    step()  # warm-up
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    params = sum(p.numel() for p in model.parameters())
    return {
        "preset": preset,
        "input": f"{w}x{h}",
        "params_M": params / 1e6,
        "anchors": b,
        "images": b * (2 + n),
        "s_per_iter": float(np.median(times)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["lite", "paper"])
    ap.add_argument("--iters", type=int, default=3, help="timed iterations (after 1 warm-up)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--batch-size", type=int, default=None, help="anchors per step")
    ap.add_argument("--n-neg", type=int, default=None, help="negatives per anchor")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch CPU threads")
    ap.add_argument(
        "--precisions", nargs="+", default=["fp32"], choices=("fp32", "bf16"), help="autocast"
    )
    args = ap.parse_args()
    dev = select_device(args.device)
    flags = ""
    if dev.type == "cpu":
        from evpr.runtime.backends import cpu_fingerprint

        flags = f", CPU flags {' '.join(cpu_fingerprint()['flags'])}"
    print(f"device: {dev}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}{flags}")
    print(
        f"{'preset':8s} {'input':>8s} {'params':>8s} {'threads':>7s} {'prec':>5s} {'anchors':>8s} "
        f"{'images':>7s} {'s/iter':>8s} {'img/s':>7s} {'vs fp32':>8s}"
    )
    for p in args.presets:
        for th in args.threads if dev.type == "cpu" else [torch.get_num_threads()]:
            torch.set_num_threads(th)
            base = None
            for prec in args.precisions:
                r = bench(p, args.iters, dev, args.batch_size, args.n_neg, prec)
                base = base or r["s_per_iter"]
                print(
                    f"{r['preset']:8s} {r['input']:>8s} {r['params_M']:7.1f}M {th:7d} {prec:>5s} "
                    f"{r['anchors']:8d} {r['images']:7d} {r['s_per_iter']:8.2f} "
                    f"{r['images'] / r['s_per_iter']:7.1f} {base / r['s_per_iter']:7.2f}x",
                    flush=True,
                )


if __name__ == "__main__":
    main()
