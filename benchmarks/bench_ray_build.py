"""``evpr index build`` locally against ``--ray`` on this machine, in images/s, in one run.

Writes ``--images`` synthetic 640x480 JPEGs and a CSV, then builds the same index three ways with
the same models: locally (one process, ``--threads`` inference threads), on a local Ray cluster
with ``--threads`` actors of one thread each, and on Ray with one actor of ``--threads``
threads. The embedding rate is the builder's own (``manifest.json`` -> ``build.embedding``);
the wall time includes starting Ray (a cluster that is already up does not pay it). Each Ray
index is checked to equal the local one.

    .venv/bin/python benchmarks/bench_ray_build.py [--models demo/models] [--images 1000]
        [--threads 2] [--shard-size 100]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _images(folder: Path, n: int) -> Path:
    import cv2

    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    rows = ["path,lat,lon,id"]
    for i in range(n):
        small = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
        img = cv2.resize(small, (640, 480), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"{i:06d}.jpg"), img)
        rows.append(f"{folder / f'{i:06d}.jpg'},{-27.47 + i * 1e-4:.6f},153.02,img{i}")
    csv = folder.parent / "db.csv"
    csv.write_text("\n".join(rows) + "\n")
    return csv


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--models", type=Path, default=Path("demo/models"))
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shard-size", type=int, default=100)
    args = ap.parse_args(argv)
    if not (args.models / "model.json").is_file():
        raise SystemExit(f"{args.models}: not a MODEL_DIR (run make demo, or pass --models)")

    import faiss

    from index_builder.build import main as build

    with tempfile.TemporaryDirectory(prefix="bench-ray-") as tmp:
        root = Path(tmp)
        csv = _images(root / "imgs", args.images)
        t = args.threads
        runs = [
            ("local", {"threads": t}),
            (f"ray, {t} actors x 1 thread", {"threads": 1, "ray": "local", "workers": t}),
            (f"ray, 1 actor x {t} threads", {"threads": t, "ray": "local", "workers": 1}),
        ]
        rows, first = [], None
        for name, kw in runs:
            out = root / name.replace(" ", "_").replace(",", "")
            t0 = time.perf_counter()
            build(images_csv=csv, models=args.models, out=out, shard_size=args.shard_size, **kw)
            wall = time.perf_counter() - t0
            emb = json.loads((out / "manifest.json").read_text())["build"]["embedding"]
            index = faiss.read_index(str(out / "index.faiss"))
            vec = index.reconstruct_n(0, index.ntotal)
            if first is None:
                first = vec
            same = float(np.abs(vec - first).max())
            rows.append((name, emb["images_per_s"], emb.get("steady_images_per_s"), wall, same))
    print(
        f"{args.images} JPEGs 640x480, models {args.models}, shards of {args.shard_size}, "
        f"{os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f})\n"
    )
    print(
        "| build | embedding images/s (all) | vs local | after the first shard | vs local | "
        "wall s (Ray start included) | max abs diff vs local |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    base = rows[0][1]
    for name, rate, steady, wall, same in rows:
        st = f"{steady:.1f} | {steady / base:.2f}x" if steady else "- | -"
        print(f"| {name} | {rate:.1f} | {rate / base:.2f}x | {st} | {wall:.1f} | {same:.1e} |")
    best = max(r[1] for r in rows[1:]) / base
    steady_best = max((r[2] or 0) for r in rows[1:]) / base
    print(
        f"\nbest Ray / local: {best:.2f}x overall, {steady_best:.2f}x after the first shard -> "
        f"{'PASS' if max(best, steady_best) >= 0.8 else 'FAIL'} (within 20 %)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
