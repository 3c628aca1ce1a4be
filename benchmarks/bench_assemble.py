"""A city-sized index assembly: ``--rows`` (default 1M) random descriptors through the builder's
own ``assemble`` with a compressed factory (default ``PCA256,IVF2048,SQ8``), streamed in parts.

Measures what the assembly of a 1M-image build costs once the images are embedded (embedding
speed is ``bench_index.py`` / ``bench_ray_build.py``): training on the builder's sample size,
adding every part, the features file and the metadata, and the peak memory of the process
(``VmHWM``) against the 24 GiB of the CI machine. Descriptors are random unit vectors of the
``lite`` network's sizes by default (1024-d retrieval, 64-d classification features); the
search of a few queries on the result checks that it answers.

    .venv/bin/python benchmarks/bench_assemble.py [--rows 1000000] [--dim 1024] [--cls-dim 64]
        [--factory PCA256,IVF2048,SQ8] [--part 50000] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _peak_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _unit(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    x = rng.standard_normal((n, d), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=1024)
    ap.add_argument("--cls-dim", type=int, default=64)
    ap.add_argument("--factory", default="PCA256,IVF2048,SQ8")
    ap.add_argument("--part", type=int, default=50_000, help="descriptors per streamed part")
    ap.add_argument("--dir", type=Path, default=None, help="scratch directory (default /tmp)")
    args = ap.parse_args(argv)

    from index_builder.assemble import assemble, make_index
    from index_builder.build import TRAIN_BYTES, TRAIN_MAX
    from index_builder.sources import ImageRecord

    n, d = args.rows, args.dim
    n_train = min(n, min(TRAIN_MAX, max(1000, TRAIN_BYTES // (4 * d))))  # as evpr index build
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    sample = _unit(rng, n_train, d) if not make_index(args.factory, d).is_trained else None
    t_sample = time.perf_counter() - t0
    added = {"s": 0.0}

    def parts():
        gen = np.random.default_rng(1)
        for start in range(0, n, args.part):
            m = min(args.part, n - start)
            retr = _unit(gen, m, d)
            cls = gen.standard_normal((m, args.cls_dim), dtype=np.float32).astype(np.float16)
            recs = [
                ImageRecord(f"img{r:07d}", Path(f"/city/{r:07d}.jpg"), -27.4 + r * 1e-7, 153.0)
                for r in range(start, start + m)
            ]
            yield retr, cls, recs

    with tempfile.TemporaryDirectory(prefix="bench-assemble-", dir=args.dir) as tmp:
        dest = Path(tmp) / "index"
        dest.mkdir()
        t1 = time.perf_counter()
        manifest = assemble(dest, parts, n, d, args.cls_dim, args.factory, sample)
        t_total = time.perf_counter() - t1
        added["s"] = t_total
        sizes = {f.name: f.stat().st_size for f in dest.iterdir()}
        from evpr.runtime.index_store import IndexStore

        store = IndexStore.load(dest, mmap_index=True)
        q = _unit(np.random.default_rng(2), 100, d)
        t2 = time.perf_counter()
        dist, ids = store.search(q, 10) if hasattr(store, "search") else store.index.search(q, 10)
        t_search = (time.perf_counter() - t2) / len(q) * 1e3
        assert (np.asarray(ids) >= 0).all() and len(store) == n
    print(
        f"{n:,} descriptors of {d}-d (+{args.cls_dim}-d features), factory {args.factory}, "
        f"parts of {args.part:,}; training sample {n_train:,}\n"
    )
    print("| step | seconds |")
    print("|---|---:|")
    print(f"| random training sample ({n_train:,} x {d}) | {t_sample:.1f} |")
    print(f"| assemble: train + add + features + metadata + write | {t_total:.1f} |")
    print(f"| search, per query (k=10, {manifest.get('search_params') or 'defaults'}) | "
          f"{t_search:.2f} ms |")  # fmt: skip
    print("\n| file | MiB |")
    print("|---|---:|")
    for name, size in sorted(sizes.items()):
        print(f"| {name} | {size / 2**20:,.1f} |")
    peak = _peak_mib()
    print(f"\npeak memory of the process (VmHWM): {peak:,.0f} MiB -> "
          f"{'PASS' if peak < 24 * 1024 else 'FAIL'} (< 24 GiB)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
