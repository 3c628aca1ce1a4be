"""``evpr evaluate``: the paper's Tables II and III for trained checkpoints on a dataset.

Protocol (:mod:`evpr.evaluation.protocol`): database = the ``split`` (test) samples of
``daytime``, queries = the ``split`` samples of every traverse, correct within 35 m,
Recall@N for N = 1, 5, 10, 15, 20, 30, with the chance level of every cell.

Hybrid re-ranking depth K: ``rerank_k="auto"`` (the default) chooses K on the ``val`` split
(database = daytime val, queries = val of every traverse) as the candidate of
:data:`K_CANDIDATES` with the best mean hybrid Recall@1 over the scenarios (ties: the
smaller K); the choice and the val figures of every candidate are stored in the results.

Outputs in ``out``: ``results.json`` (every number), ``tables.md`` (Table II, Table III,
per-traverse table) and ``recall_curves.png``.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from evpr.datasets.format import Dataset, Sample
from evpr.errors import DatasetError, EvprError, ModelError, is_int_at_least
from evpr.evaluation import methods as M
from evpr.evaluation import protocol as P
from evpr.evaluation import sequences as S
from evpr.evaluation import tables as T
from evpr.events.edges import EdgeConfig, shortlist_edge_costs

log = logging.getLogger(__name__)

FORMAT = "evpr-evaluation/1"
#: Checkpoint roles: the cross-modal network and the three Table II baselines.
ROLES = ("cross_modal", "rgb", "aps", "events")
#: (query, database) modality each baseline role must have been trained on.
BASELINE_MODALITIES = {"rgb": ("rgb", "rgb"), "aps": ("aps", "aps"), "events": ("event", "event")}
#: Re-ranking depths tried on val when ``rerank_k="auto"``.
K_CANDIDATES = (5, 10, 20, 30, 50, 100)
#: K used when ``rerank_k="auto"`` but the dataset has no val split to choose on.
FALLBACK_RERANK_K = 30
CHECKPOINT_NAMES = ("best.pt", "checkpoint.pt", "last.pt", "model.pt")


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint file, or a training RUN_DIR holding one of :data:`CHECKPOINT_NAMES`."""
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir():
        for name in CHECKPOINT_NAMES:
            if (path / name).is_file():
                return path / name
        raise ModelError(f"{path}: no checkpoint in it (looked for {', '.join(CHECKPOINT_NAMES)})")
    raise ModelError(f"{path}: no such checkpoint")


class _Split:
    """Database and query samples of one split."""

    def __init__(self, ds: Dataset, split: str):
        if P.DATABASE_TRAVERSE not in ds.traverses:
            raise DatasetError(f"{ds.root}: no '{P.DATABASE_TRAVERSE}' traverse for the database")
        self.split = split
        self.db = ds.samples(P.DATABASE_TRAVERSE, split)
        self.queries = {t: ds.samples(t, split) for t in ds.traverses}
        self.queries = {t: q for t, q in self.queries.items() if q}
        self.latlon = {t: _latlon(q) for t, q in self.queries.items()}
        self.scenario = {t: P.scenario_of(t) for t in self.queries}
        self.scenarios = P.order_scenarios(self.scenario.values())


def _latlon(samples: list[Sample]) -> np.ndarray:
    return np.array([[s.lat, s.lon] for s in samples], dtype=np.float64).reshape(-1, 2)


def _score(sp: _Split, ranked: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per-traverse and per-scenario (pooled) results of one method."""
    out: dict[str, dict] = {"traverses": {}, "scenarios": {}}
    db_ll = _latlon(sp.db)
    for t, r in ranked.items():
        out["traverses"][t] = P.score_ranking(r, sp.latlon[t], db_ll).to_dict()
    for sc in sp.scenarios:
        ts = [t for t in ranked if sp.scenario[t] == sc]
        if not ts:
            continue
        width = min(ranked[t].shape[1] for t in ts)
        r = np.concatenate([ranked[t][:, :width] for t in ts])
        ll = np.concatenate([sp.latlon[t] for t in ts])
        out["scenarios"][sc] = P.score_ranking(r, ll, db_ll).to_dict()
    return out


def _chance(sp: _Split) -> dict[str, dict]:
    """Chance Recall@N per traverse and per scenario (pooled), keys as in the JSON."""
    db_ll = _latlon(sp.db)
    trav = {t: P.chance_of(sp.latlon[t], db_ll) for t in sp.queries}
    scen = {}
    for sc in sp.scenarios:
        ll = np.concatenate([sp.latlon[t] for t in sp.queries if sp.scenario[t] == sc])
        scen[sc] = P.chance_of(ll, db_ll)
    return {"scenarios": _str_keys(scen), "traverses": _str_keys(trav)}


def _str_keys(d: dict[str, dict[int, float]]) -> dict[str, dict[str, float]]:
    return {c: {str(n): v for n, v in x.items()} for c, x in d.items()}


class _Runner:
    """Embeds splits with checkpoints, sharing the event-frame cache."""

    def __init__(self, ds: Dataset, device: Any, batch_size: int):
        self.ds = ds
        self.device = device
        self.batch_size = batch_size
        self.loader = M.InputLoader(ds)

    def embed(self, model, ckpt: dict, sp: _Split, tag: str):
        q_mod, d_mod = M.checkpoint_modalities(ckpt)
        spec = ckpt["preprocess"]
        kw = dict(loader=self.loader, device=self.device, batch_size=self.batch_size)
        db = M.embed_samples(model, "database", sp.db, d_mod, spec, desc=f"{tag} db", **kw)
        qs = {
            t: M.embed_samples(model, "query", q, q_mod, spec, desc=f"{tag} {t}", **kw)
            for t, q in sp.queries.items()
        }
        return db, qs

    def embed_windows(self, model, ckpt: dict, sp: _Split, windows_ms) -> dict[str, list]:
        """Per traverse: the query embeddings (:class:`~evpr.evaluation.methods.Embeddings`)
        of each window length (ms)."""
        q_mod, _ = M.checkpoint_modalities(ckpt)
        out: dict[str, list] = {t: [] for t in sp.queries}
        kw = dict(loader=self.loader, device=self.device, batch_size=self.batch_size)
        for w in windows_ms:
            spec = _window_spec(ckpt, w)
            for t, q in sp.queries.items():
                e = M.embed_samples(model, "query", q, q_mod, spec, desc=f"{w:g} ms {t}", **kw)
                out[t].append(e)
        return out


def _window_spec(ckpt: dict, window_ms: float) -> dict:
    """The checkpoint's preprocessing spec with its event window set to ``window_ms``."""
    import copy

    spec = copy.deepcopy(ckpt["preprocess"])
    frame = dict(spec["event"].get("frame") or {})
    frame["window_us"] = int(round(float(window_ms) * 1000))
    spec["event"]["frame"] = frame
    return spec


def _sequence_methods(
    runner: _Runner,
    model,
    ckpt: dict,
    sp: _Split,
    db,
    qs,
    retrieved: dict[str, np.ndarray],
    lengths,
    windows_ms,
    method: str,
    costs: str = "distance",
) -> tuple[dict[str, dict], dict]:
    """The temporal-window ensemble and sequence-matching methods: ``({key: method}, info)``.

    ``costs``: ``distance`` (squared descriptor distances), ``fused`` (with the re-ranker's
    logits over the whole shortlist and the checkpoint's fused weight, as the service's
    sessions do when they re-rank), or ``auto`` (fused where the checkpoint's val choice
    re-ranks with a fused weight, as the service does by default; else distance)."""
    from evpr.sequence import SequenceParams

    method = "seqslam" if method == "auto" else method  # the database is an ordered traverse
    params = SequenceParams()
    served = _served(ckpt) or {}
    weight = float(served.get("distance_weight") or 0.0)
    if not lengths:  # a window ensemble alone: no sequence rows, nothing to cost
        costs = "distance"
    elif costs == "auto":
        costs = "fused" if served.get("helps") and weight > 0 else "distance"
    if costs == "fused" and not weight > 0:
        raise EvprError(
            "fused sequence costs need a checkpoint whose re-ranker stage chose a fused weight "
            "> 0 (model metrics rerank_distance_weight); use --sequence-costs distance"
        )
    methods: dict[str, dict] = {}
    q_retr = {t: q.retr for t, q in qs.items()}
    q_cls = {t: [q.cls] for t, q in qs.items()}
    spread = None
    if windows_ms:
        by_window = runner.embed_windows(model, ckpt, sp, windows_ms)
        q_cls = {t: [e.cls for e in v] for t, v in by_window.items()}
        fused = {t: S.fused_queries([e.retr for e in v]) for t, v in by_window.items()}
        q_retr = {t: f[0] for t, f in fused.items()}
        spread = {t: f[1] for t, f in fused.items()}
        depth = max(P.RECALL_NS)
        retrieved = {t: M.retrieve(q, db.retr, depth) for t, q in q_retr.items()}
        methods["windows"] = {
            "label": f"Ours (retrieval, windows {'/'.join(f'{w:g}' for w in windows_ms)} ms)",
            **_score(sp, retrieved),
        }
    short = {t: r[:, : S.SEQUENCE_DEPTH] for t, r in retrieved.items()}
    logits = edge = None
    edge_weight = float(served.get("edge_weight") or 0.0)
    if costs == "fused":  # a window ensemble's logit is the mean of its windows' logits
        dev = runner.device
        logits = {
            t: np.mean([M.rerank_scores(model, c, db.cls[r], dev) for c in q_cls[t]], axis=0)
            for t, r in short.items()
        }
        if edge_weight > 0:
            edge = _edge_costs(runner, ckpt, sp, short, windows_ms)
    for length in lengths:
        ranked = S.sequence_rankings(
            sp.queries, q_retr, short, sp.db, db.retr, int(length), method, params, spread,
            logits, weight, edge, edge_weight,
        )  # fmt: skip
        methods[S.method_key(length, windows_ms, costs)] = {
            "label": S.method_label(length, method, windows_ms, costs),
            "length": int(length),
            **_score(sp, ranked),
        }
    info = {
        "method": method,
        "lengths": [int(v) for v in lengths],
        "windows_ms": [float(w) for w in windows_ms] if windows_ms else None,
        "depth": S.SEQUENCE_DEPTH,
        "costs": costs,
        "distance_weight": weight if costs == "fused" else None,
        "edge_weight": edge_weight if costs == "fused" else None,
        "params": params.to_dict(),
        "how": "each traverse's queries in time order; query n ranked over queries n-L+1..n",
    }
    return methods, info


def _edge_config(ckpt: dict) -> EdgeConfig:
    """The edge check's parameters the checkpoint's re-ranker stage chose with (its metrics'
    ``edge_check``), else the defaults."""
    d = (ckpt.get("metrics") or {}).get("edge_check")
    return EdgeConfig.from_dict(d) if isinstance(d, dict) else EdgeConfig()


def _edge_costs(
    runner: _Runner, ckpt: dict, sp: _Split, ranked: dict[str, np.ndarray], windows_ms=None
) -> dict[str, np.ndarray]:
    """Per traverse: float32 (Q, L) edge costs of the ``ranked`` candidates; with
    ``windows_ms``, averaged over the windows' frames of an ensemble (as the service averages
    them), else of the model's one window."""
    cfg = _edge_config(ckpt)
    q_mod, d_mod = M.checkpoint_modalities(ckpt)
    specs = [_window_spec(ckpt, w) for w in windows_ms] if windows_ms else [ckpt["preprocess"]]
    db = M.edge_maps(runner.loader, sp.db, d_mod, specs[0], cfg)
    out = {}
    for t, r in ranked.items():
        costs = [
            shortlist_edge_costs(
                M.edge_maps(runner.loader, sp.queries[t], q_mod, spec, cfg), db, r, cfg
            )
            for spec in specs
        ]
        out[t] = np.mean(costs, axis=0).astype(np.float32)
    return out


def _choose_k(runner: _Runner, model, ckpt: dict, val: _Split) -> tuple[int, dict, dict, dict]:
    """The hybrid's depth K (classifier order), the fused score's (depth, weight) and the
    fused score with the edge check's (depth, weight, edge weight), each with the best mean
    Recall@1 over the val scenarios (:func:`evpr.scoring.choose_fusion`)."""
    from evpr.scoring import DISTANCE_WEIGHTS, EDGE_WEIGHTS, choose_fusion, reorder_top

    db, qs = runner.embed(model, ckpt, val, "val")
    cands = [k for k in K_CANDIDATES if k <= len(val.db)] or [len(val.db)]
    retrieved = {t: M.retrieve(q.retr, db.retr, max(cands)) for t, q in qs.items()}
    logits = {
        t: M.rerank_scores(model, qs[t].cls, db.cls[r], runner.device) for t, r in retrieved.items()
    }
    sq = {t: M.squared_distances(qs[t], db, r) for t, r in retrieved.items()}
    edge = _edge_costs(runner, ckpt, val, retrieved)

    def r1(k: int, w: float, e: float) -> float:
        ranked = {
            t: reorder_top(r, logits[t][:, :k], sq[t], w, edge[t], e) for t, r in retrieved.items()
        }
        res = _score(val, ranked)["scenarios"]
        vals = [v["recall"]["1"] for v in res.values() if v["n_queries"]]
        return float(np.mean(vals)) if vals else -1.0

    pure = choose_fusion(r1, cands, (0.0,))
    fused = choose_fusion(r1, cands, DISTANCE_WEIGHTS)
    with_edges = choose_fusion(r1, cands, DISTANCE_WEIGHTS, edge_weights=EDGE_WEIGHTS)
    best = pure["depth"]
    log.info("rerank K chosen on val: %d (mean Recall@1 %s)", best, pure["table"]["0.0"])
    sel = {
        "how": "chosen on val: best mean hybrid Recall@1 over scenarios",
        "val_mean_recall_at_1": pure["table"]["0.0"],
    }
    fusion = {
        "depth": fused["depth"],
        "distance_weight": fused["distance_weight"],
        "how": "depth and weight chosen on val: best mean Recall@1 over scenarios",
        "val_mean_recall_at_1": fused["table"],
    }
    fusion_edges = {
        "depth": with_edges["depth"],
        "distance_weight": with_edges["distance_weight"],
        "edge_weight": with_edges["edge_weight"],
        "edge_check": _edge_config(ckpt).to_dict(),
        "how": "depth and weights chosen on val: best mean Recall@1 over scenarios",
        "val_mean_recall_at_1": with_edges.get("edge_table", {}),
    }
    return best, sel, fusion, fusion_edges


def main(
    dataset: Path,
    checkpoints: Mapping[str, Path] | Path | str,
    out: Path,
    rerank_k: int | str = "auto",
    split: str = "test",
    device: str = "auto",
    overwrite: bool = False,
    batch_size: int = 32,
    sequence: list[int] | tuple[int, ...] | None = None,
    windows_ms: list[float] | tuple[float, ...] | None = None,
    sequence_method: str = "auto",
    sequence_costs: str = "auto",
) -> Path:
    """Evaluate checkpoints with the paper's protocol and write the tables.

    Args:
        dataset: dataset directory (``docs/dataset-format.md``).
        checkpoints: ``{role: checkpoint}`` with roles from :data:`ROLES` (``cross_modal``
            gives Table III and the "Ours" rows; ``rgb``/``aps``/``events`` the Table II
            baselines), or a single path taken as ``cross_modal``. A RUN_DIR is accepted
            for a checkpoint file.
        out: output directory (``results.json``, ``tables.md``, ``recall_curves.png``).
        rerank_k: hybrid re-ranking depth K, or ``"auto"`` (chosen on val).
        split: the split evaluated (the paper: ``test``).
        device: ``auto`` / ``cpu`` / ``cuda``.
        overwrite: redo an existing ``out``.
        batch_size: inference batch size.
        sequence: sequence lengths L (e.g. ``[1, 2, 5, 10]``): a "sequence L" row each
            (:mod:`evpr.evaluation.sequences`); None: none.
        windows_ms: window lengths of a temporal-window ensemble (e.g. ``[10, 25, 50]``): a
            "windows" row, and the sequence rows use its fused distances; None: none.
        sequence_method: ``auto`` (= ``seqslam``: the database is an ordered traverse),
            ``seqslam`` or ``hmm``.
        sequence_costs: what the sequence rows match on: ``distance``, ``fused`` (the
            re-ranker's logits over the whole shortlist, with the checkpoint's fused weight:
            the service's sessions when they re-rank) or ``auto`` (what the service does by
            default: fused where the checkpoint's val choice re-ranks with a fused weight).

    Returns:
        ``out``.
    """
    out = Path(out)
    if (out / "results.json").is_file() and not overwrite:
        log.info("%s exists; skipping (pass overwrite=True / --overwrite to redo)", out)
        return out
    if isinstance(checkpoints, (str, os.PathLike)):
        checkpoints = {"cross_modal": Path(checkpoints)}
    unknown = [r for r in checkpoints if r not in ROLES]
    if unknown:
        raise EvprError(f"unknown checkpoint role(s) {unknown} (expected {', '.join(ROLES)})")
    if not checkpoints:
        raise EvprError("no checkpoint to evaluate")
    if rerank_k != "auto" and (not str(rerank_k).isdigit() or int(rerank_k) < 1):
        raise EvprError(f"rerank_k must be a positive integer or 'auto', got {rerank_k!r}")
    if not is_int_at_least(batch_size, 1):
        raise EvprError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if sequence is not None and (
        not sequence or not all(is_int_at_least(v, 1) and v <= 1000 for v in sequence)
    ):
        raise EvprError(f"sequence lengths must be integers in 1..1000, got {sequence!r}")
    if windows_ms is not None and (
        not windows_ms
        or len(windows_ms) > 8
        or not all(isinstance(w, (int, float)) and 0 < w <= 10_000 for w in windows_ms)
    ):
        raise EvprError(f"windows_ms must be 1-8 lengths in (0, 10000] ms, got {windows_ms!r}")
    if sequence_costs not in S.COSTS:
        raise EvprError(f"sequence_costs must be one of {S.COSTS}, got {sequence_costs!r}")
    if sequence_method not in ("auto", "hmm", "seqslam"):
        raise EvprError(f"sequence_method must be auto, hmm or seqslam, got {sequence_method!r}")
    paths = {r: resolve_checkpoint(p) for r, p in checkpoints.items()}

    from evpr.model import load_checkpoint
    from evpr.model.device import select_device

    dev = select_device(device)
    ds = Dataset.open(dataset)
    sp = _Split(ds, split)
    if not sp.db:
        raise DatasetError(f"{ds.root}: '{P.DATABASE_TRAVERSE}' has no '{split}' samples")
    runner = _Runner(ds, dev, batch_size)
    ns = list(P.RECALL_NS)
    results: dict[str, Any] = {
        "format": FORMAT,
        "dataset": {"name": ds.name, "root": str(ds.root)},
        "protocol": {
            "database_traverse": P.DATABASE_TRAVERSE,
            "split": split,
            "radius_m": float(P.MATCH_RADIUS_M),
            "ns": ns,
            "database_size": len(sp.db),
            "scenarios": sp.scenarios,
            "traverses": sp.scenario,
            "unanswerable_queries": "excluded (no database sample within the radius)",
        },
        "device": str(dev),
        "methods": {},
        "checkpoints": {},
        "timing_s": {},
    }
    results["chance"] = _chance(sp)

    for role, path in paths.items():
        t0 = time.perf_counter()
        model, ckpt = load_checkpoint(path, dev)
        model.eval()
        q_mod, d_mod = M.checkpoint_modalities(ckpt)
        _check_role(role, path, q_mod, d_mod)
        results["checkpoints"][role] = {
            "path": str(path),
            "query": q_mod,
            "database": d_mod,
            "epoch": ckpt.get("epoch"),
            "preset": (ckpt.get("config") or {}).get("name"),
        }
        k = None
        if role == "cross_modal":
            if rerank_k == "auto":
                val = _Split(ds, "val") if split != "val" else sp
                if val.db and val.queries:
                    k, sel, fusion, fusion_edges = _choose_k(runner, model, ckpt, val)
                else:
                    k, sel = FALLBACK_RERANK_K, {"how": "no val split: fallback default"}
                    fusion = fusion_edges = None
            else:
                k, sel = int(rerank_k), {"how": "given"}
                fusion = _model_fusion(ckpt, k)
                fusion_edges = _model_fusion(ckpt, k, edges=True)
            results["rerank_k"], results["rerank_k_selection"] = k, sel
            results["fusion"] = fusion
            results["fusion_edges"] = fusion_edges
        db, qs = runner.embed(model, ckpt, sp, role)
        fu = results.get("fusion") if role == "cross_modal" else None
        fe = results.get("fusion_edges") if role == "cross_modal" else None
        served = _served(ckpt) if role == "cross_modal" else None
        if served is not None:
            results["served"] = served
        depths = [k or 0, (fu or {}).get("depth", 0), (fe or {}).get("depth", 0)]
        depths.append((served or {}).get("depth", 0))
        depth = max(max(ns), *depths)
        retrieved = {t: M.retrieve(q.retr, db.retr, depth) for t, q in qs.items()}
        edge = None
        if role == "cross_modal" and (fe or (served or {}).get("edge_weight")):
            edge = _edge_costs(
                runner, ckpt, sp, {t: r[:, : max(depths)] for t, r in retrieved.items()}
            )
        keys = {"cross_modal": "retrieval"}.get(role, role)
        results["methods"][keys] = {"label": T.METHOD_LABELS[keys], **_score(sp, retrieved)}
        if role == "cross_modal":
            hybrid = {
                t: M.hybrid_ranking(model, qs[t], db, r, k, dev) for t, r in retrieved.items()
            }
            results["methods"]["hybrid"] = {
                "label": T.METHOD_LABELS["hybrid"],
                **_score(sp, hybrid),
            }
            if fu is not None:
                fk, fw = int(fu["depth"]), float(fu["distance_weight"])
                fused = {
                    t: M.hybrid_ranking(model, qs[t], db, r, fk, dev, fw)
                    for t, r in retrieved.items()
                }
                results["methods"]["fused"] = {
                    "label": T.METHOD_LABELS["fused"],
                    **_score(sp, fused),
                }
            if fe is not None and edge is not None:
                ek, ew, ee = int(fe["depth"]), float(fe["distance_weight"]), fe["edge_weight"]
                ranked = {
                    t: M.hybrid_ranking(model, qs[t], db, r, ek, dev, ew, edge[t], ee)
                    for t, r in retrieved.items()
                }
                results["methods"]["fused_edges"] = {
                    "label": T.METHOD_LABELS["fused_edges"],
                    **_score(sp, ranked),
                }
            if served is not None:  # what POST /localize re-ranks with by default
                sk, sw, se = served["depth"], served["distance_weight"], served["edge_weight"]
                ranked = {
                    t: M.hybrid_ranking(
                        model, qs[t], db, r, sk, dev, sw, None if edge is None else edge[t], se
                    )
                    for t, r in retrieved.items()
                }
                results["methods"]["served"] = {
                    "label": T.METHOD_LABELS["served"],
                    **_score(sp, ranked),
                }
            if sequence or windows_ms:
                extra, info = _sequence_methods(
                    runner,
                    model,
                    ckpt,
                    sp,
                    db,
                    qs,
                    retrieved,
                    list(sequence or []),
                    list(windows_ms or []),
                    sequence_method,
                    sequence_costs,
                )
                results["methods"].update(extra)
                results["sequence"] = info
            lengths = list(sequence or CONFIDENCE_LENGTHS)
            results["confidence"] = _confidence(runner, model, ckpt, sp, db, qs, lengths)
        results["timing_s"][role] = round(time.perf_counter() - t0, 2)
        log.info("%s evaluated in %.1f s", role, results["timing_s"][role])
    results["empty_event_windows"] = runner.loader.n_empty
    # keep the method order of the tables regardless of the order checkpoints were given
    results["methods"] = {k: results["methods"][k] for k in T.method_order(results["methods"])}
    return _write(results, out)


#: Sequence lengths whose p_correct is judged when ``--sequence`` names none.
CONFIDENCE_LENGTHS = (5, 10)


def _confidence(runner: _Runner, model, ckpt: dict, sp: _Split, db, qs, lengths: list[int]) -> dict:
    """The ``confidence`` block (:mod:`evpr.evaluation.confidence`): the checkpoint's
    calibrators judged on this split's shortlists, the classifier scoring all of them."""
    from evpr.confidence.fitting import RANKED_DEPTH, Database, RankedSplit
    from evpr.evaluation.confidence import confidence_results

    calibration = (ckpt.get("metrics") or {}).get("calibration")
    if calibration is None:
        return confidence_results(None, {}, Database.of_stretch(np.zeros((0, 2))), {}, [], [])
    served = _served(ckpt) or {}
    short = {t: M.retrieve(q.retr, db.retr, RANKED_DEPTH) for t, q in qs.items()}
    edge = _edge_costs(runner, ckpt, sp, short) if served.get("edge_weight") else None
    splits = {
        t: RankedSplit(
            query_latlon=sp.latlon[t],
            query_t_s=np.array([s.t_us / 1e6 for s in sp.queries[t]]),
            ranked=r,
            sq_dist=M.squared_distances(qs[t], db, r).astype(np.float64),
            logits=M.rerank_scores(model, qs[t].cls, db.cls[r], runner.device).astype(np.float64),
            edge=None if edge is None else edge[t].astype(np.float64),
        )
        for t, r in short.items()
    }
    fused = bool(served.get("helps")) and float(served.get("distance_weight") or 0.0) > 0
    db_order = np.array([s.index for s in sp.db], dtype=np.float64)  # the route order
    database = Database.of_stretch(_latlon(sp.db), db_order)
    return confidence_results(
        calibration, splits, database, sp.scenario, sp.scenarios, lengths, fused=fused
    )


def _served(ckpt: dict) -> dict | None:
    """The re-ranking the service applies by default to this checkpoint's export: the depth and
    weight its re-ranker stage chose on val (``model.json``'s ``rerank_depth`` and
    ``rerank_distance_weight``), or None for a checkpoint without that choice."""
    m = ckpt.get("metrics") or {}
    if not m.get("best_rerank_k"):
        return None
    return {
        "depth": int(m["best_rerank_k"]),
        "distance_weight": float(m.get("rerank_distance_weight") or 0.0),
        "edge_weight": float(m.get("rerank_edge_weight") or 0.0),
        "helps": m.get("rerank_helps"),
        "how": "the checkpoint's choice on val (model.json rerank_depth, "
        "rerank_distance_weight, rerank_edge_weight)",
    }


def _model_fusion(ckpt: dict, k: int, edges: bool = False) -> dict | None:
    """The fused score the checkpoint's training chose on val (its weight, at depth ``k``; with
    ``edges``, and its edge weight), or None when it chose the classifier order (or, with
    ``edges``, no edge check)."""
    m = ckpt.get("metrics") or {}
    w = float(m.get("rerank_distance_weight") or 0.0)
    e = float(m.get("rerank_edge_weight") or 0.0)
    if not w or (edges and not e):
        return None
    out = {"depth": int(k), "distance_weight": w, "how": "weights from the checkpoint"}
    if edges:
        out["edge_weight"] = e
    return out


def _check_role(role: str, path: Path, q_mod: str, d_mod: str) -> None:
    if role == "cross_modal":
        if q_mod != "event" or d_mod not in ("rgb", "aps"):
            raise ModelError(
                f"{path}: a cross-modal checkpoint must map event queries to rgb/aps, "
                f"it maps {q_mod} -> {d_mod}"
            )
    elif BASELINE_MODALITIES[role] != (q_mod, d_mod):
        want = " -> ".join(BASELINE_MODALITIES[role])
        raise ModelError(
            f"{path}: the {role!r} baseline must map {want}, it maps {q_mod} -> {d_mod}"
        )


def _write(results: dict, out: Path) -> Path:
    out = out.absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    T.write_json(results, tmp / "results.json")
    T.write_markdown(results, tmp / "tables.md")
    T.plot_curves(results, tmp / "recall_curves.png")
    if out.exists():
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        shutil.rmtree(old, ignore_errors=True)
    os.replace(tmp, out)
    log.info("wrote %s", out)
    return out
