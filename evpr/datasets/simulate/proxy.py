"""A quick, model-free check of a dataset's difficulty: nearest-neighbour place recognition.

Each sample is reduced to a tiny normalised descriptor (the image or event frame area-resized
to 32 x 24 and patch-normalised, as in SeqSLAM) and matched against the database traverse (daytime, test split)
of the same modality, as the paper's single-modality baselines are (Ji et al., Table II:
"RGB (camera)", "RGB (DAVIS)", "Event (DAVIS)"); a match is correct within 35 m. This is not
a learned method: it only says whether a modality's appearance survives the change of
illumination. On the synthetic route RGB should collapse at night while event frames stay
alike. ``python -m evpr.datasets.simulate.proxy DATASET`` prints the table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from evpr.core.errors import EmptyWindowError
from evpr.core.geo import MATCH_RADIUS_M, latlon_of, pairwise_m
from evpr.datasets.format import Dataset
from evpr.events.frame import event_frame

SIZE = (32, 24)
PATCH = 4
MODALITIES = ("rgb", "aps", "events")


def descriptor(img: np.ndarray) -> np.ndarray:
    """float32 unit-norm descriptor of a grey or BGR uint8 image: area-resized to 32 x 24, then
    patch-normalised in 4 x 4 patches (each to zero mean, unit variance), as SeqSLAM does
    (Milford & Wyeth, ICRA 2012) to discount illumination."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    v = cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
    p = v.reshape(SIZE[1] // PATCH, PATCH, SIZE[0] // PATCH, PATCH)
    p = (p - p.mean(axis=(1, 3), keepdims=True)) / (p.std(axis=(1, 3), keepdims=True) + 2.0)
    v = p.ravel()
    return v / (np.linalg.norm(v) + 1e-6)


def describe(
    ds: Dataset, traverse: str, modality: str, split: str
) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors (N, D) and positions (N, 2) of a traverse's samples of ``split``."""
    samples = ds.samples(traverse, split)
    w, h = ds.sensor
    out = []
    if modality == "events":
        ar = ds.events(traverse)
        for s in samples:
            try:
                fr = event_frame(ar.window(s.t_us - 25_000, s.t_us), w, h, t_end_us=s.t_us)
            except EmptyWindowError:
                fr = np.full((h, w), 255, np.uint8)
            out.append(descriptor(fr))
    else:
        for s in samples:
            out.append(descriptor(cv2.imread(str(getattr(s, modality)), cv2.IMREAD_GRAYSCALE)))
    pos = latlon_of(samples)
    return np.stack(out), pos


def recall(
    q: np.ndarray, q_pos: np.ndarray, db: np.ndarray, db_pos: np.ndarray, ns=(1, 5)
) -> dict[int, float]:
    """Recall@N of cosine nearest neighbours within :data:`MATCH_RADIUS_M`."""
    order = np.argsort(-(q @ db.T), axis=1)
    ok = pairwise_m(q_pos, db_pos) <= MATCH_RADIUS_M
    hit = np.take_along_axis(ok, order, axis=1)
    return {n: float(hit[:, :n].any(axis=1).mean()) for n in ns}


def proxy_table(root: str | Path, split: str = "test", database: str = "daytime") -> dict:
    """``{modality: {traverse: {1: r@1, 5: r@5}}}``; the database is ``database``'s ``split``."""
    ds = Dataset.open(root)
    out: dict = {}
    for m in MODALITIES:
        db, db_pos = describe(ds, database, m, split)
        out[m] = {}
        for t in ds.traverses:
            q, q_pos = (db, db_pos) if t == database else describe(ds, t, m, split)
            out[m][t] = recall(q, q_pos, db, db_pos)
    return out


def format_table(table: dict) -> str:
    travs = list(next(iter(table.values())))
    lines = ["modality  N  " + " ".join(f"{t:>8}" for t in travs)]
    for m, rows in table.items():
        for n in (1, 5):
            lines.append(f"{m:<8} {n:>2}  " + " ".join(f"{rows[t][n]:8.2f}" for t in travs))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--split", default="test")
    args = ap.parse_args(argv)
    print(format_table(proxy_table(args.dataset, args.split)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
