"""``evpr evaluate``: the paper's Tables II and III for trained checkpoints on a dataset.

Protocol (:mod:`evpr.learning.evaluation.protocol`): database = the ``split`` (test) samples of
``daytime``, queries = the ``split`` samples of every traverse, correct within 35 m,
Recall@N for N = 1, 5, 10, 15, 20, 30, with the chance level of every cell.

Map scale (``map_scale=True``, the default): the cross-modal rows again with the database =
the whole ``daytime`` traverse (every split: the route a robot's map holds), the same queries
(:mod:`evpr.learning.evaluation.splits`), in the results' ``map_scale`` block.

Hybrid re-ranking depth K: ``rerank_k="auto"`` (the default) chooses K on the ``val`` split
(database = daytime val, queries = val of every traverse) as the candidate of
:data:`~evpr.learning.evaluation.choice.K_CANDIDATES` with the best mean hybrid Recall@1 over the
scenarios (ties: the smaller K); the choice and the val figures of every candidate are stored
in the results.

Outputs in ``out``: ``results.json`` (every number), ``tables.md`` (Table II, Table III,
per-traverse table, map scale) and ``recall_curves.png``.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evpr.core.atomic import replace_dir, tmp_sibling
from evpr.core.errors import DatasetError, EvprError, ModelError, is_int_at_least
from evpr.core.geo import latlon_of
from evpr.datasets.format import Dataset
from evpr.learning.evaluation import methods, protocol, report, tables
from evpr.learning.evaluation import sequences as seq
from evpr.learning.evaluation.choice import Reordering, RerankChoice, rerank_choice, served_choice
from evpr.learning.evaluation.runner import Runner
from evpr.learning.evaluation.sequence_rows import sequence_rows
from evpr.learning.evaluation.splits import Split, chance, score

log = logging.getLogger(__name__)

FORMAT = "evpr-evaluation/1"
#: Checkpoint roles: the cross-modal network and the three Table II baselines.
ROLES = ("cross_modal", "rgb", "aps", "events")
#: (query, database) modality each baseline role must have been trained on.
BASELINE_MODALITIES = {"rgb": ("rgb", "rgb"), "aps": ("aps", "aps"), "events": ("event", "event")}
CHECKPOINT_NAMES = ("best.pt", "checkpoint.pt", "last.pt", "model.pt")
#: Sequence lengths whose p_correct is judged when ``--sequence`` names none.
CONFIDENCE_LENGTHS = (5, 10)


@dataclass(frozen=True)
class Options:
    """What the cross-modal checkpoint is evaluated with (see :func:`main`)."""

    rerank_k: int | str = "auto"
    sequence: tuple[int, ...] = ()
    windows_ms: tuple[float, ...] = ()
    sequence_method: str = "auto"
    sequence_costs: str = "auto"
    map_scale: bool = True

    @classmethod
    def from_arguments(
        cls, rerank_k, sequence, windows_ms, sequence_method, sequence_costs, map_scale
    ) -> Options:
        """The options of :func:`main`'s arguments; raises :class:`EvprError` naming the first
        bad one (``sequence`` / ``windows_ms``: None for none, else non-empty)."""
        if rerank_k != "auto" and (not str(rerank_k).isdigit() or int(rerank_k) < 1):
            raise EvprError(f"rerank_k must be a positive integer or 'auto', got {rerank_k!r}")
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
        if sequence_costs not in seq.COSTS:
            raise EvprError(f"sequence_costs must be one of {seq.COSTS}, got {sequence_costs!r}")
        if sequence_method not in ("auto", "hmm", "seqslam"):
            raise EvprError(
                f"sequence_method must be auto, hmm or seqslam, got {sequence_method!r}"
            )
        return cls(
            rerank_k, tuple(sequence or ()), tuple(windows_ms or ()), sequence_method,
            sequence_costs, bool(map_scale),
        )  # fmt: skip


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
    map_scale: bool = True,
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
            (:mod:`evpr.learning.evaluation.sequences`); None: none.
        windows_ms: window lengths of a temporal-window ensemble (e.g. ``[10, 25, 50]``): a
            "windows" row, and the sequence rows use its fused distances; None: none.
        sequence_method: ``auto`` (= ``seqslam``: the database is an ordered traverse),
            ``seqslam`` or ``hmm``.
        sequence_costs: what the sequence rows match on: ``distance``, ``fused`` (the
            re-ranker's logits over the whole shortlist, with the checkpoint's fused weight:
            the service's sessions when they re-rank) or ``auto`` (what the service does by
            default: fused where the checkpoint's val choice re-ranks with a fused weight).
        map_scale: also score the cross-modal rows and the sequence rows against the whole
            daytime traverse (the ``map_scale`` block).

    Returns:
        ``out``.
    """
    out = Path(out)
    if (out / "results.json").is_file() and not overwrite:
        log.info("%s exists; skipping (pass overwrite=True / --overwrite to redo)", out)
        return out
    if isinstance(checkpoints, (str, os.PathLike)):
        checkpoints = {"cross_modal": Path(checkpoints)}
    _check_arguments(checkpoints, batch_size)
    opts = Options.from_arguments(
        rerank_k, sequence, windows_ms, sequence_method, sequence_costs, map_scale
    )
    paths = {r: resolve_checkpoint(p) for r, p in checkpoints.items()}

    from evpr.learning.model.device import select_device

    dev = select_device(device)
    ds = Dataset.open(dataset)
    sp = Split(ds, split)
    if not sp.db:
        raise DatasetError(f"{ds.root}: '{protocol.DATABASE_TRAVERSE}' has no '{split}' samples")
    runner = Runner(ds, dev, batch_size)
    results: dict[str, Any] = {
        "format": FORMAT,
        "dataset": {"name": ds.name, "root": str(ds.root)},
        "protocol": _paper_protocol(sp),
        "device": str(dev),
        "methods": {},
        "checkpoints": {},
        "timing_s": {},
        "chance": chance(sp),
    }
    for role, path in paths.items():
        _evaluate_role(results, role, path, runner, ds, sp, opts)
    results["empty_event_windows"] = runner.loader.n_empty
    # keep the method order of the tables regardless of the order checkpoints were given
    results["methods"] = {k: results["methods"][k] for k in tables.method_order(results["methods"])}
    return _write(results, out)


def _check_arguments(checkpoints: Mapping, batch_size) -> None:
    """Raise :class:`EvprError` naming the first bad checkpoint role or batch size."""
    unknown = [r for r in checkpoints if r not in ROLES]
    if unknown:
        raise EvprError(f"unknown checkpoint role(s) {unknown} (expected {', '.join(ROLES)})")
    if not checkpoints:
        raise EvprError("no checkpoint to evaluate")
    if not is_int_at_least(batch_size, 1):
        raise EvprError(f"batch_size must be an integer >= 1, got {batch_size!r}")


def _paper_protocol(sp: Split) -> dict:
    """The paper's protocol block (its keys as before the map-scale protocol existed)."""
    info = sp.protocol_info()
    info.pop("database")
    info.pop("database_splits")
    return info


def _evaluate_role(results: dict, role: str, path: Path, runner: Runner, ds, sp, opts) -> None:
    """Load one checkpoint and add its rows (and, for ``cross_modal``, its blocks)."""
    from evpr.learning.model import load_checkpoint

    t0 = time.perf_counter()
    model, ckpt = load_checkpoint(path, runner.device)
    model.eval()
    q_mod, d_mod = methods.checkpoint_modalities(ckpt)
    _check_role(role, path, q_mod, d_mod)
    results["checkpoints"][role] = {
        "path": str(path),
        "query": q_mod,
        "database": d_mod,
        "epoch": ckpt.get("epoch"),
        "preset": (ckpt.get("config") or {}).get("name"),
    }
    if role == "cross_modal":
        _cross_modal(results, runner, model, ckpt, ds, sp, opts)
    else:
        db, qs = runner.embed(model, ckpt, sp, role)
        retrieved = {
            t: methods.retrieve(q.retr, db.retr, max(protocol.RECALL_NS)) for t, q in qs.items()
        }
        results["methods"][role] = {"label": tables.METHOD_LABELS[role], **score(sp, retrieved)}
    results["timing_s"][role] = round(time.perf_counter() - t0, 2)
    log.info("%s evaluated in %.1f s", role, results["timing_s"][role])


def _cross_modal(results: dict, runner: Runner, model, ckpt: dict, ds, sp: Split, opts) -> None:
    """The cross-modal rows: retrieval, the re-ranked rows, the sequence rows, the
    ``confidence`` block and (``opts.map_scale``) the ``map_scale`` block."""
    val = None
    if opts.rerank_k == "auto":
        val = Split(ds, "val") if sp.split != "val" else sp
    choice = rerank_choice(runner, model, ckpt, val, opts.rerank_k)
    results.update(choice.to_results())
    db, qs = runner.embed(model, ckpt, sp, "cross_modal")
    rows, retrieved = ranked_rows(runner, model, ckpt, sp, db, qs, choice.reorderings())
    results["methods"].update(rows)
    if opts.sequence or opts.windows_ms:
        extra, info = sequence_rows(
            runner, model, ckpt, sp, db, qs, retrieved, list(opts.sequence),
            list(opts.windows_ms), opts.sequence_method, opts.sequence_costs,
        )  # fmt: skip
        results["methods"].update(extra)
        results["sequence"] = info
    lengths = list(opts.sequence or CONFIDENCE_LENGTHS)
    results["confidence"] = _confidence(runner, model, ckpt, sp, db, qs, lengths)
    if opts.map_scale:
        results["map_scale"] = map_scale(runner, model, ckpt, ds, sp, qs, choice, opts)


def ranked_rows(
    runner: Runner,
    model,
    ckpt: dict,
    sp: Split,
    db: methods.Embeddings,
    qs: dict,
    reorderings: list[Reordering],
) -> tuple[dict[str, dict], dict[str, np.ndarray]]:
    """The retrieval row and one row per re-ordering: ``({key: method}, retrieved)``, with
    ``retrieved`` the traverses' int (Q, L) retrieval rankings (L: the deepest row's depth,
    at least the largest Recall@N)."""
    policies = [r.policy for r in reorderings]
    depth = max(max(protocol.RECALL_NS), *(p.depth for p in policies))
    retrieved = {t: methods.retrieve(q.retr, db.retr, depth) for t, q in qs.items()}
    edge = None
    if any(p.edge_weight for p in policies):
        top = max(p.depth for p in policies)
        edge = runner.edge_costs(ckpt, sp, {t: r[:, :top] for t, r in retrieved.items()})
    rows = {"retrieval": {"label": tables.METHOD_LABELS["retrieval"], **score(sp, retrieved)}}
    for ro in reorderings:
        p, dev = ro.policy, runner.device
        ranked = {
            t: methods.hybrid_ranking(
                model,
                qs[t],
                db,
                r,
                p.depth,
                dev,
                p.distance_weight,
                None if edge is None else edge[t],
                p.edge_weight,
            )  # fmt: skip
            for t, r in retrieved.items()
        }
        rows[ro.key] = {"label": tables.METHOD_LABELS[ro.key], **score(sp, ranked)}
    return rows, retrieved


def map_scale(
    runner: Runner, model, ckpt: dict, ds, sp: Split, qs: dict, choice: RerankChoice, opts
) -> dict:
    """The ``map_scale`` block: the same queries and rows (retrieval, re-ranked, sequence)
    against the whole daytime traverse. Shaped like the results (``protocol``, ``chance``,
    ``methods``), so the tables read it the same way."""
    route = Split(ds, sp.split, database="route")
    db = runner.embed_database(model, ckpt, route, "route")
    rows, retrieved = ranked_rows(runner, model, ckpt, route, db, qs, choice.reorderings())
    block: dict[str, Any] = {"protocol": route.protocol_info(), "chance": chance(route)}
    if opts.sequence:
        extra, info = sequence_rows(
            runner, model, ckpt, route, db, qs, retrieved, list(opts.sequence), [],
            opts.sequence_method, opts.sequence_costs,
        )  # fmt: skip
        rows.update(extra)
        block["sequence"] = info
    block["methods"] = {k: rows[k] for k in tables.method_order(rows)}
    return block


def _confidence(runner: Runner, model, ckpt: dict, sp: Split, db, qs, lengths: list[int]) -> dict:
    """The ``confidence`` block (:mod:`evpr.learning.evaluation.confidence`): the checkpoint's
    calibrators judged on this split's shortlists, the classifier scoring all of them."""
    from evpr.confidence.ranked import RANKED_DEPTH, Database, RankedSplit
    from evpr.learning.evaluation.confidence import confidence_results

    calibration = (ckpt.get("metrics") or {}).get("calibration")
    if calibration is None:
        return confidence_results(None, {}, Database.of_stretch(np.zeros((0, 2))), {}, [], [])
    served = served_choice(ckpt) or {}
    short = {t: methods.retrieve(q.retr, db.retr, RANKED_DEPTH) for t, q in qs.items()}
    edge = runner.edge_costs(ckpt, sp, short) if served.get("edge_weight") else None
    splits = {
        t: RankedSplit.of_shortlists(
            sp.queries[t],
            r,
            methods.squared_distances(qs[t], db, r),
            methods.rerank_scores(model, qs[t].cls, db.cls[r], runner.device),
            None if edge is None else edge[t],
        )
        for t, r in short.items()
    }
    fused = bool(served.get("helps")) and float(served.get("distance_weight") or 0.0) > 0
    db_order = np.array([s.index for s in sp.db], dtype=np.float64)  # the route order
    database = Database.of_stretch(latlon_of(sp.db), db_order)
    return confidence_results(
        calibration, splits, database, sp.scenario, sp.scenarios, lengths, fused=fused
    )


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
    """Write the outputs into a temporary sibling, then swap it in (:mod:`evpr.core.atomic`)."""
    out = out.absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(out)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    report.write_json(results, tmp / "results.json")
    report.write_markdown(results, tmp / "tables.md")
    report.plot_curves(results, tmp / "recall_curves.png")
    replace_dir(tmp, out)
    log.info("wrote %s", out)
    return out
