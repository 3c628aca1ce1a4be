"""Geographic, non-overlapping train / val / test splits.

A place must fall in the same split in every traverse (Ji et al., Sec. IV-A: "We divide each
traverse into 3 splits that are geographically non-overlapping"). We therefore split by the
position *along a reference route*: every sample, of any traverse, is projected onto the
reference traverse's polyline, and contiguous stretches of that route are given to train, val
and test in proportion to :data:`TABLE_I_FRACTIONS` (or any fractions). An optional gap
(metres of route left out between two splits) keeps the 35 m evaluation neighbourhoods of two
splits apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from evpr.core.errors import DatasetError
from evpr.core.geo import EARTH_RADIUS_M

SPLITS = ("train", "val", "test")

#: Sample counts of the paper's Table I (Brisbane-Event-VPR, all traverses together).
TABLE_I_COUNTS = {"train": 27469, "val": 2649, "test": 2685}
#: The same as fractions: about 83.7 / 8.1 / 8.2 % of the ~8 km route.
TABLE_I_FRACTIONS = {k: v / sum(TABLE_I_COUNTS.values()) for k, v in TABLE_I_COUNTS.items()}


def _local_xy(latlon: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Equirectangular metres east / north of ``origin`` (accurate over a few km)."""
    lat0 = np.radians(origin[0])
    d = np.radians(np.asarray(latlon, dtype=np.float64) - origin)
    return np.stack([d[..., 1] * np.cos(lat0) * EARTH_RADIUS_M, d[..., 0] * EARTH_RADIUS_M], -1)


def _resample(xy: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Route vertices every ``step_m`` along the polyline ``xy`` (ends kept); ``(xy, along_m)``."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    along = np.unique(np.concatenate([np.arange(0.0, cum[-1], step_m), cum[-1:]]))
    return np.stack([np.interp(along, cum, xy[:, 0]), np.interp(along, cum, xy[:, 1])], 1), along


def project_to_route(
    latlon: np.ndarray, route_latlon: np.ndarray, chunk: int = 1024, step_m: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """Project positions onto a route polyline.

    The route is resampled every ``step_m`` along its path; each position is projected onto
    the two segments around its nearest vertex (corners are cut by at most ``step_m / 2``).

    Args:
        latlon: (N, 2) positions in degrees.
        route_latlon: (M, 2) route vertices in degrees, in travel order (M >= 1).
        chunk: positions processed at a time (memory chunk x M float64).
        step_m: vertex spacing of the resampled route, metres.

    Returns:
        ``(along_m (N,), offset_m (N,))``: distance along the route (metres, local
        equirectangular frame) of the closest route point, and the distance to it.
    """
    route = np.asarray(route_latlon, dtype=np.float64).reshape(-1, 2)
    pts = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)
    if len(route) == 0:
        raise DatasetError("cannot project onto an empty route")
    origin = route[0]
    r, cum = _resample(_local_xy(route, origin), step_m)
    p_all = _local_xy(pts, origin)
    if len(r) == 1:
        return np.zeros(len(pts)), np.linalg.norm(p_all - r[0], axis=-1)
    rr = (r**2).sum(1)
    nearest = np.empty(len(pts), dtype=np.int64)
    for lo in range(0, len(pts), chunk):
        p = p_all[lo : lo + chunk]
        # |r|^2 - 2 p.r without BLAS (a 2-wide matmul is slow under thread contention)
        d2 = rr[None, :] - 2.0 * (p[:, :1] * r[None, :, 0] + p[:, 1:] * r[None, :, 1])
        nearest[lo : lo + chunk] = d2.argmin(axis=1)
    best_along = np.zeros(len(pts))
    best_off = np.full(len(pts), np.inf)
    for j0 in (nearest - 1, nearest):  # the segments before and after the nearest vertex
        j = np.clip(j0, 0, len(r) - 2)
        a, seg = r[j], r[j + 1] - r[j]
        u = np.clip(((p_all - a) * seg).sum(1) / np.maximum((seg**2).sum(1), 1e-12), 0.0, 1.0)
        off = np.linalg.norm(a + u[:, None] * seg - p_all, axis=1)
        better = off < best_off
        best_off[better] = off[better]
        best_along[better] = (cum[j] + u * (cum[j + 1] - cum[j]))[better]
    return best_along, best_off


def route_length_xy(route_latlon: np.ndarray) -> float:
    """Length of a route in the frame of :func:`project_to_route`, metres."""
    route = np.asarray(route_latlon, dtype=np.float64).reshape(-1, 2)
    if len(route) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(_local_xy(route, route[0]), axis=0), axis=1).sum())


def split_by_distance(
    along_m: np.ndarray,
    route_length_m: float,
    fractions: Mapping[str, float] = TABLE_I_FRACTIONS,
    order: Sequence[str] = SPLITS,
    gap_m: float = 0.0,
) -> np.ndarray:
    """Label positions along a route by contiguous stretches.

    The route ``[0, route_length_m]`` is cut into consecutive stretches, one per split in
    ``order``, of lengths proportional to ``fractions``. Positions within ``gap_m / 2`` of a
    cut are labelled ``""`` (left out of every split).

    Returns:
        ``<U5`` array (N,) of split names (or "").
    """
    along = np.asarray(along_m, dtype=np.float64)
    f = np.array([float(fractions.get(s, 0.0)) for s in order])
    if np.any(f < 0) or f.sum() <= 0:
        raise DatasetError(f"split fractions must be >= 0 and not all 0, got {dict(fractions)}")
    cuts = np.cumsum(f / f.sum())[:-1] * route_length_m  # (S-1,)
    idx = np.searchsorted(cuts, along, side="right")
    labels = np.asarray(list(order), dtype="<U5")[idx]
    if gap_m > 0 and len(cuts):
        near = np.abs(along[:, None] - cuts[None, :]).min(axis=1) < gap_m / 2
        labels[near] = ""
    return labels


def assign_splits(
    traverses: Mapping[str, np.ndarray],
    reference: str | None = None,
    fractions: Mapping[str, float] = TABLE_I_FRACTIONS,
    order: Sequence[str] = SPLITS,
    gap_m: float = 0.0,
) -> dict[str, np.ndarray]:
    """Geographically consistent splits for several traverses of one route.

    Args:
        traverses: name -> (N_i, 2) sample positions in degrees, in travel order.
        reference: traverse whose path defines "along the route" (default ``daytime`` if
            present, else the first).
        fractions, order, gap_m: as :func:`split_by_distance`.

    Returns:
        name -> (N_i,) split labels ("" where left out in a gap).
    """
    if not traverses:
        return {}
    if reference is None:
        reference = "daytime" if "daytime" in traverses else next(iter(traverses))
    if reference not in traverses:
        raise DatasetError(f"reference traverse {reference!r} not among {list(traverses)}")
    route = np.asarray(traverses[reference], dtype=np.float64).reshape(-1, 2)
    length = route_length_xy(route)
    out = {}
    for name, latlon in traverses.items():
        along, _ = project_to_route(latlon, route)
        out[name] = split_by_distance(along, length, fractions, order, gap_m)
    return out


def _neighbour_pairs(xy: np.ndarray, radius_m: float, batch: int = 4096):
    """Yield ``(i, j)`` index arrays of all pairs closer than ``radius_m`` (grid hashing)."""
    cell = np.floor(xy / radius_m).astype(np.int64) + (1 << 30)
    key = cell[:, 0] * (1 << 31) + cell[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    for b0 in range(0, len(xy), batch):
        idx = np.arange(b0, min(len(xy), b0 + batch))
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                k = (cell[idx, 0] + dx) * (1 << 31) + cell[idx, 1] + dy
                lo, hi = np.searchsorted(ks, k, "left"), np.searchsorted(ks, k, "right")
                cnt = hi - lo
                if not cnt.any():
                    continue
                i = np.repeat(idx, cnt)
                pos = (
                    np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
                )
                j = order[pos]
                near = ((xy[i] - xy[j]) ** 2).sum(1) <= radius_m**2
                yield i[near], j[near]


def inconsistent_samples(
    positions: Mapping[str, np.ndarray], labels: Mapping[str, Sequence[str]], radius_m: float = 20.0
) -> list[tuple[str, int, str, str]]:
    """Samples whose split disagrees with every nearby sample of the other traverses.

    A sample is flagged when at least one sample of another traverse lies within ``radius_m``
    and none of those shares its split (at a split boundary some neighbours always do).

    Returns:
        ``(traverse, index, split, neighbours' majority split)`` per flagged sample.
    """
    names = [n for n in positions if len(np.asarray(positions[n]).reshape(-1, 2))]
    if len(names) < 2:
        return []
    pts = [np.asarray(positions[n], dtype=np.float64).reshape(-1, 2) for n in names]
    start = np.cumsum([0] + [len(p) for p in pts])
    xy = _local_xy(np.concatenate(pts), pts[0][0])
    trav = np.repeat(np.arange(len(names)), [len(p) for p in pts])
    vocab, lab = np.unique(
        np.concatenate([np.asarray(labels[n], dtype=str) for n in names]), return_inverse=True
    )
    counts = np.zeros((len(xy), len(vocab)), np.int64)  # neighbours in other traverses, per split
    for i, j in _neighbour_pairs(xy, radius_m):
        other = trav[i] != trav[j]
        np.add.at(counts, (i[other], lab[j[other]]), 1)
    has_nb = counts.sum(1) > 0
    flagged = np.flatnonzero(has_nb & (counts[np.arange(len(xy)), lab] == 0))
    out = []
    for f in flagged:
        t = int(trav[f])
        out.append(
            (names[t], int(f - start[t]), str(vocab[lab[f]]), str(vocab[counts[f].argmax()]))
        )
    return out
