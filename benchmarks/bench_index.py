"""Index building and search: embedding throughput and FAISS index trade-offs.

1. Embedding (images/s through the image branch, preprocessing included, same images, same
   threads, same run): torch eager vs ONNX Runtime fp32 vs ONNX Runtime int8 (static QDQ).
   ``--checkpoint CKPT --models MODEL_DIR`` time yours; without them a randomly initialised
   checkpoint of ``--preset`` (default lite) is written and exported to a scratch directory
   (weights do not change the speed). int8 comes from MODEL_DIR when it was exported with
   ``--quantize``, else the fp32 graph is quantised here on synthetic calibration images.
2. Search: latency, memory per image and recall of Flat vs compressed indexes at 10k, 100k and
   1M database vectors of the lite descriptor size (``--paper-dims``: 32768). Descriptors are
   synthetic (a power-law spectrum of rank 128 plus noise, L2-normalised); each query is a
   database place seen again (its latent code perturbed, fresh noise), and R@1 / R@10 count
   how often that place comes back first / in the top 10 (the re-ranker sees the top K). Build
   and search are timed in CPU seconds (one thread by default), which stay meaningful on a
   loaded machine; bytes per image are those of the serialised index.

    .venv/bin/python benchmarks/bench_index.py [--sizes 10000,100000,1000000]
        [--paper-dims --sizes 10000,100000]
        [--checkpoint CKPT --models MODEL_DIR] [--skip-embedding] [--skip-search]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning threads on a shared machine

from index_builder.build import TRAIN_BYTES, TRAIN_MAX  # noqa: E402

CHUNK = 20_000


# --- 1. embedding ---------------------------------------------------------------------------
def _scratch_models(preset: str, scratch: Path) -> tuple[Path, Path]:
    from evpr.learning.model import CrossModalNet, get_preset
    from evpr.learning.model.checkpoint import save_checkpoint
    from model_export.export import main as export_main

    ckpt = save_checkpoint(scratch / "random.pt", CrossModalNet(get_preset(preset)))
    return ckpt, export_main(checkpoint=ckpt, out=scratch / "models")


def _images(n: int, seed: int = 0) -> list[np.ndarray]:
    import cv2

    rng = np.random.default_rng(seed)
    return [
        cv2.resize(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (640, 480)) for _ in range(n)
    ]


def _rate(fn, batch: list, reps: int) -> tuple[float, float]:
    """(images/s wall clock, CPU ms per image over all threads)."""
    fn(batch)  # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(reps):
        fn(batch)
    n = reps * len(batch)
    return n / (time.perf_counter() - t0), 1000 * (time.process_time() - c0) / n


def bench_embedding(args: argparse.Namespace, scratch: Path) -> None:
    import onnxruntime as ort
    import torch

    from evpr.core.preprocess import preprocess_images
    from evpr.learning.model.checkpoint import load_checkpoint
    from evpr.runtime.models import read_model_json

    if args.checkpoint and args.models:
        ckpt, models = Path(args.checkpoint), Path(args.models)
    else:
        print(f"(no --checkpoint/--models: random {args.preset} weights, exported to {scratch})")
        ckpt, models = _scratch_models(args.preset, scratch)
    meta = read_model_json(models)
    spec = meta["preprocess"]["image"]
    int8 = models / "image_branch.int8.onnx"
    if not int8.is_file():
        from model_export.quantize import quantize_graph

        int8 = scratch / "image_branch.int8.onnx"
        calib = [preprocess_images(_images(4, seed=s), spec) for s in range(4)]
        quantize_graph(models / "image_branch.onnx", int8, "image", calib)
    torch.set_num_threads(args.threads)
    net, _ = load_checkpoint(ckpt, "cpu")
    branch = net.image_branch.eval()

    def torch_fn(imgs):
        with torch.inference_mode():
            return branch(torch.from_numpy(preprocess_images(imgs, spec)))

    def ort_fn(path):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = args.threads, 1
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # shared CPU
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        return lambda imgs: sess.run(None, {"image": preprocess_images(imgs, spec)})

    runners = {
        "torch eager fp32": torch_fn,
        "onnxruntime fp32": ort_fn(models / "image_branch.onnx"),
    }
    runners["onnxruntime int8"] = ort_fn(int8)
    size = f"{spec['width']}x{spec['height']}"
    print(f"\nEmbedding: image branch of {meta.get('preset')} at {size}, {args.threads} threads")
    print(f"(load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    print(f"{'runtime':<18} {'batch':>5} {'images/s':>9} {'ms/image':>9} {'CPU ms/image':>12}")
    for batch in (1, 16):
        imgs = _images(batch, seed=batch)
        reps = max(2, int(args.embed_images // batch))
        for name, fn in runners.items():
            r, cpu = _rate(fn, imgs, reps)
            print(f"{name:<18} {batch:>5} {r:>9.1f} {1000 / r:>9.2f} {cpu:>12.2f}")


# --- 2. search ------------------------------------------------------------------------------
class Synthetic:
    """Deterministic L2-normalised descriptors; chunk ``i`` is regenerated from seed (s, i)."""

    def __init__(self, dim: int, rank: int = 128, noise: float = 0.5, seed: int = 0):
        rng = np.random.default_rng(seed)
        scale = (np.arange(rank) + 1.0) ** -0.5
        self.basis = (rng.standard_normal((rank, dim)) * scale[:, None] / math.sqrt(dim)).astype(
            np.float32
        )
        self.dim, self.rank, self.noise, self.seed = dim, rank, noise, seed
        self.chunk_n = max(1000, min(CHUNK, 2**28 // (4 * dim)))  # <= 256 MiB a chunk

    def _latent(self, i: int, n: int) -> tuple[np.ndarray, np.random.Generator]:
        rng = np.random.default_rng([self.seed, i])
        return rng.standard_normal((n, self.rank), dtype=np.float32), rng

    def _embed(self, z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = z @ self.basis
        x += rng.standard_normal(x.shape, dtype=np.float32) * (self.noise / math.sqrt(self.dim))
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    def chunk(self, i: int, n: int) -> np.ndarray:
        z, rng = self._latent(i, n)
        return self._embed(z, rng)

    def chunks(self, n: int):
        for i, lo in enumerate(range(0, n, self.chunk_n)):
            yield self.chunk(i, min(self.chunk_n, n - lo))

    def queries(self, n_db: int, n_q: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """``n_q`` places of the first chunk seen again: their latent code moved by ``eps``
        (relative) and fresh noise added, as a query of another modality would differ."""
        z, _ = self._latent(0, min(self.chunk_n, n_db))
        rng = np.random.default_rng([self.seed, 10**6])
        rows = np.sort(rng.choice(len(z), n_q, replace=False))
        zq = z[rows] + eps * rng.standard_normal((n_q, self.rank), dtype=np.float32)
        return self._embed(zq, rng), rows


def factories(n: int, dim: int, hnsw_1m: bool) -> list[str]:
    nlist = 2 ** round(math.log2(4 * math.sqrt(n)) - 1)  # ~2 sqrt(N) lists
    pca = min(256, dim // 2)
    ivf = f"IVF{nlist}"
    out = ["Flat", f"PCAW{pca},{ivf},PQ32", f"PCA{pca},{ivf},PQ32", f"PCA{pca},{ivf},SQ8"]
    if n < 1_000_000 or hnsw_1m:
        out += [f"PCA{pca},HNSW32", "HNSW32"] if n <= 100_000 else [f"PCA{pca},HNSW32"]
    return out


def _index_bytes(index) -> int:
    import faiss

    with tempfile.NamedTemporaryFile(dir=os.environ.get("TMPDIR", "/tmp")) as f:
        faiss.write_index(index, f.name)
        return os.path.getsize(f.name)


def bench_one(
    data: Synthetic, n: int, factory: str, q: np.ndarray, truth: np.ndarray, args
) -> dict:
    import faiss

    from index_builder.assemble import default_search_params, make_index, train_index

    index = make_index(factory, data.dim)  # as the builder makes it
    faiss.omp_set_num_threads(args.faiss_threads)
    build_cpu = 0.0  # CPU seconds of train + add, all threads (data generation excluded)
    if not index.is_trained:
        n_train = min(n, args.train_size, max(1000, TRAIN_BYTES // (4 * data.dim)))
        sample = np.concatenate(
            [
                c
                for _, c in zip(
                    range(math.ceil(n_train / data.chunk_n)), data.chunks(n), strict=False
                )
            ]
        )
        t0 = time.process_time()
        train_index(index, sample[:n_train], factory)  # as the builder trains it
        build_cpu += time.process_time() - t0
        del sample
    for c in data.chunks(n):
        t0 = time.process_time()
        index.add(c)
        build_cpu += time.process_time() - t0
    nbytes = _index_bytes(index)
    default = default_search_params(index, factory)
    rows = []
    for params in _sweep(default):
        if params:
            faiss.ParameterSpace().set_index_parameters(index, params)
        rows.append(
            {
                "n": n,
                "factory": factory,
                "params": params or "-",
                "build_s": build_cpu,
                "bytes": nbytes / n,
                **_time_search(index, q, truth, args),
            }
        )
        build_cpu = float("nan")  # printed once per index
    return rows


def _sweep(default: str) -> list[str]:
    """The builder's default search parameters, then a 4x more thorough setting."""
    if not default:
        return [""]
    more = ",".join(f"{k}={int(v) * 4}" for k, v in (p.split("=") for p in default.split(",")))
    return [default, more]


def _time_search(index, q: np.ndarray, truth: np.ndarray, args) -> dict:
    """Search in CPU time of one thread (robust on a loaded machine): single queries, batch."""
    import faiss

    faiss.omp_set_num_threads(1)
    lat, t_lat = [], time.perf_counter()
    for i in range(len(q)):  # one query at a time, as the service searches
        s = time.thread_time()
        index.search(q[i : i + 1], 10)
        lat.append(time.thread_time() - s)
        if i + 1 >= args.latency_queries and time.perf_counter() - t_lat > 2.0:
            break
    s = time.thread_time()
    _, ids = index.search(q, 10)
    qps = len(q) / max(time.thread_time() - s, 1e-9)
    faiss.omp_set_num_threads(args.faiss_threads)
    return {
        "p50_ms": 1000 * float(np.median(lat)),
        "p95_ms": 1000 * float(np.percentile(lat, 95)),
        "qps": qps,
        "r1": float(np.mean(ids[:, 0] == truth)),
        "r10": float(np.mean((ids == truth[:, None]).any(1))),
    }


def bench_search(args: argparse.Namespace) -> None:

    dim = 32768 if args.paper_dims else args.dim
    data = Synthetic(dim)
    cls_bytes = 2 * (4096 if args.paper_dims else args.cls_dim)
    print(
        f"\nSearch: {dim}-d synthetic descriptors, {args.queries} queries, k=10; build: CPU "
        f"seconds on {args.faiss_threads} thread(s); search: CPU time of 1 thread (1 query, and batched)"
    )
    print(
        f"(per image on disk add {cls_bytes} B of float16 classification features + ~100 B metadata)"
    )
    head = f"{'N':>8} {'factory':<24} {'search':<12} {'build cpu-s':>11} {'B/image':>8} {'p50 ms':>7} {'p95 ms':>7} {'batch q/s':>9} {'R@1':>5} {'R@10':>5}"
    print(head)
    for n in args.sizes:
        q, truth = data.queries(n, args.queries, args.query_noise)
        for factory in args.factories or factories(n, dim, args.hnsw_1m):
            need_gb = (
                n * dim * 4 / 2**30
                if factory.startswith("Flat") or factory.startswith("HNSW")
                else 0.5
            )
            if need_gb > args.max_gb:
                print(
                    f"{n:>8} {factory:<24} skipped: needs ~{need_gb:.0f} GiB (> --max-gb {args.max_gb:g})"
                )
                continue
            for r in bench_one(data, n, factory, q, truth, args):
                build = "" if math.isnan(r["build_s"]) else f"{r['build_s']:.1f}"
                print(
                    f"{r['n']:>8} {r['factory']:<24} {r['params']:<12} {build:>11} "
                    f"{r['bytes']:>8.0f} {r['p50_ms']:>7.2f} {r['p95_ms']:>7.2f} {r['qps']:>9.0f} "
                    f"{r['r1']:>5.2f} {r['r10']:>5.2f}",
                    flush=True,
                )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--models", type=Path)
    ap.add_argument("--preset", default="lite", help="preset of the scratch checkpoint (lite)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--faiss-threads", type=int, default=1, help="threads of index builds (1)")
    ap.add_argument("--embed-images", type=int, default=48, help="images timed per runner/batch")
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--dim", type=int, default=None, help="descriptor size (default: lite preset)")
    ap.add_argument("--cls-dim", type=int, default=None)
    ap.add_argument("--paper-dims", action="store_true", help="32768-d descriptors (paper)")
    ap.add_argument("--factories", default=None, help="FAISS factory strings separated by ';'")
    ap.add_argument("--queries", type=int, default=200, help="queries of the batched search")
    ap.add_argument("--latency-queries", type=int, default=30, help="min single queries timed")
    ap.add_argument(
        "--train-size", type=int, default=50_000, help=f"training sample (builder: {TRAIN_MAX})"
    )
    ap.add_argument("--query-noise", type=float, default=0.8, help="query perturbation (latent)")
    ap.add_argument("--hnsw-1m", action="store_true", help="also build HNSW at 1M (slow)")
    ap.add_argument("--max-gb", type=float, default=6.0, help="skip indexes needing more memory")
    ap.add_argument("--skip-embedding", action="store_true")
    ap.add_argument("--skip-search", action="store_true")
    args = ap.parse_args()
    args.sizes = [int(float(s)) for s in args.sizes.split(",")]
    args.factories = args.factories.split(";") if args.factories else None
    if args.dim is None or args.cls_dim is None:
        try:
            from evpr.learning.model import get_preset

            lite = get_preset("lite")
            args.dim = args.dim or lite.retrieval_dim
            args.cls_dim = args.cls_dim or lite.cls_dim
        except ImportError:  # torch missing: the lite sizes as of writing
            args.dim, args.cls_dim = args.dim or 1024, args.cls_dim or 256
    with tempfile.TemporaryDirectory(prefix="bench_index-") as tmp:
        if not args.skip_embedding:
            bench_embedding(args, Path(tmp))
        if not args.skip_search:
            bench_search(args)


if __name__ == "__main__":
    main()
