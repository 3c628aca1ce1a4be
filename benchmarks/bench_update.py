"""Live index updates at scale: ``evpr index add`` of 1,000 images to a 100k-image index and
``evpr index remove`` of 1,000, against a full rebuild's assembly, in one run.

The 100k-row index is assembled directly from random unit descriptors of the model's sizes (the
embedding of 100k images is not what is measured; ``bench_index.py`` gives embedding speed);
its metadata point at a few real JPEG files. The 1,000 added images are real JPEGs (640x480)
embedded by a randomly initialised ``--preset`` network exported in a scratch directory. Rows:
seconds and peak RSS growth of each step; ``full re-assembly`` is ``assemble`` of the same 101k
rows from scratch (no embedding), the work an update avoids beyond it.

    .venv/bin/python benchmarks/bench_update.py [--rows 100000] [--add 1000] [--factory Flat]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--add", type=int, default=1000)
    ap.add_argument("--factory", default="Flat")
    ap.add_argument("--preset", default="lite")
    args = ap.parse_args()

    import cv2

    from evpr.learning.model import CrossModalNet, get_preset
    from evpr.learning.model.checkpoint import save_checkpoint
    from evpr.runtime.index_store import IndexStore
    from evpr.runtime.models import ModelBundle
    from index_builder.assemble import assemble, make_index, train_index
    from index_builder.identity import model_identity
    from index_builder.sources import ImageRecord
    from index_builder.update import add, remove
    from model_export.export import main as export_main

    rows = []
    with tempfile.TemporaryDirectory(prefix="evpr-bench-update-") as tmp:
        scratch = Path(tmp)
        ckpt = save_checkpoint(scratch / "random.pt", CrossModalNet(get_preset(args.preset)))
        models = export_main(checkpoint=ckpt, out=scratch / "models")
        bundle = ModelBundle.load(models)
        dr, f = bundle.retrieval_dim, bundle.cls_dim
        rng = np.random.default_rng(0)
        (scratch / "img").mkdir()
        for i in range(args.add):
            img = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (640, 480))
            cv2.imwrite(str(scratch / "img" / f"{i:05d}.jpg"), img)
        csv = scratch / "add.csv"
        csv.write_text(
            "path,lat,lon,id\n"
            + "".join(
                f"img/{i:05d}.jpg,{-27.4 - i * 1e-5:.6f},153.0,new{i}\n" for i in range(args.add)
            )
        )
        records = [
            ImageRecord(f"db{i}", scratch / "img" / f"{i % 10:05d}.jpg", -27.5 + i * 1e-6, 153.0)
            for i in range(args.rows)
        ]

        def parts():
            for lo in range(0, args.rows, 8192):
                hi = min(args.rows, lo + 8192)
                r = rng.standard_normal((hi - lo, dr)).astype(np.float32)
                r /= np.linalg.norm(r, axis=1, keepdims=True)
                yield r, rng.standard_normal((hi - lo, f)).astype(np.float32), records[lo:hi]

        index = scratch / "index"
        index.mkdir()
        ident = model_identity(models)
        extra = {"models": {**ident, "identity": bundle.identity}}
        sample = None
        if not make_index(args.factory, dr).is_trained:
            sample = rng.standard_normal((min(args.rows, 20_000), dr)).astype(np.float32)
        t0 = time.perf_counter()
        m0 = _rss_mib()
        assemble(index, parts, args.rows, dr, f, args.factory, sample, None, extra)
        rows.append(
            ("assemble the base index (no embedding)", time.perf_counter() - t0, _rss_mib() - m0)
        )

        t0, m0 = time.perf_counter(), _rss_mib()
        add(index, csv, models)
        rows.append(
            (
                f"index add {args.add} images (embedding included)",
                time.perf_counter() - t0,
                _rss_mib() - m0,
            )
        )
        store = IndexStore.load(index)
        assert len(store) == args.rows + args.add
        store.close()

        t0, m0 = time.perf_counter(), _rss_mib()
        remove(index, [f"db{i}" for i in range(0, args.rows, args.rows // args.add)][: args.add])
        rows.append((f"index remove {args.add} images", time.perf_counter() - t0, _rss_mib() - m0))

        full = scratch / "full"
        full.mkdir()
        idx = make_index(args.factory, dr)
        if sample is not None:
            train_index(idx, sample, args.factory)
        t0, m0 = time.perf_counter(), _rss_mib()
        assemble(full, parts, args.rows, dr, f, args.factory, None, None, extra, index=idx)
        rows.append(
            (
                "full re-assembly of the rows (no embedding)",
                time.perf_counter() - t0,
                _rss_mib() - m0,
            )
        )
    print(
        f"\n{args.rows} rows, {dr}-d descriptors, {f}-d features, factory {args.factory}, preset {args.preset}\n"
    )
    print("| step | seconds | peak RSS growth MiB |")
    print("|---|---:|---:|")
    for name, s, m in rows:
        print(f"| {name} | {s:.1f} | {m:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
