"""The paper's tables from an evaluation's results, as markdown (the report around them, JSON
and the Recall@N curves: :mod:`evpr.learning.evaluation.report`).

Table II (Ji et al.): rows = methods x N, columns = scenarios (daytime, sunset, sunrise,
morning, night). Table III (ablation): "Ours (retrieval)" against "Ours (hybrid)". Every
table here adds a "Chance" block, the Recall@N of a blind guess over the same queries (at
N = 1 the mean fraction of the database within 35 m of a query), and the best value of each
cell among the methods is in bold.

Results dict (``results.json``), as built by :mod:`evpr.learning.evaluation.evaluate`::

    {"format": "evpr-evaluation/1", "protocol": {"ns": [...], "scenarios": [...],
     "traverses": {traverse: scenario}, ...}, "rerank_k": K,
     "chance": {"scenarios": {sc: {"1": p, ...}}, "traverses": {...}},
     "methods": {key: {"label": str, "scenarios": {sc: {"recall": {"1": r, ...},
                 "n_queries": n, ...}}, "traverses": {...}}}}
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

#: Method keys in table order and their labels (the paper's row names).
METHOD_LABELS: dict[str, str] = {
    "rgb": "RGB (camera)",
    "aps": "RGB (DAVIS)",
    "events": "Event (DAVIS)",
    "retrieval": "Ours (retrieval)",
    "hybrid": "Ours (hybrid)",
    "fused": "Ours (hybrid, fused score)",
    "fused_edges": "Ours (hybrid, fused score + edge check)",
    "served": "Ours (as served: the checkpoint's depth and weights)",
}
TABLE_II_METHODS = ("rgb", "aps", "events", "hybrid", "fused", "fused_edges")
TABLE_III_METHODS = ("retrieval", "hybrid", "fused", "fused_edges", "served")


def method_order(methods) -> list[str]:
    """Method keys in table order: the paper's (:data:`METHOD_LABELS`), then the others
    (windows, sequence rows: ``evpr.learning.evaluation.sequences``) in the order they were added."""
    known = [k for k in METHOD_LABELS if k in methods]
    return known + [k for k in methods if k not in METHOD_LABELS]


def sequence_methods(results: dict[str, Any]) -> list[str]:
    """Retrieval, the windows ensemble and the sequence rows, in order (those present)."""
    extra = [k for k in results["methods"] if k == "windows" or k.startswith("sequence_")]
    return (["retrieval"] if extra else []) + extra


def _fmt(v: float | None) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def _cell(results: dict, key: str, level: str, column: str, n: int) -> float | None:
    m = results["methods"].get(key)
    if m is None or column not in m.get(level, {}):
        return None
    return m[level][column]["recall"].get(str(n))


def _columns(results: dict[str, Any], level: str) -> list[str]:
    """The columns of ``level``: the scenarios, or every traverse, in protocol order."""
    p = results["protocol"]
    return list(p["scenarios"]) if level == "scenarios" else list(p["traverses"])


def _label(results: dict[str, Any], key: str) -> str:
    """A method's row label: its own, else the default for its key."""
    return results["methods"][key].get("label", METHOD_LABELS.get(key, key))


def recall_table(
    results: dict[str, Any],
    methods: Sequence[str],
    level: str = "scenarios",
    columns: Sequence[str] | None = None,
    chance: bool = True,
) -> str:
    """A markdown table laid out like the paper's Table II: methods x N rows, one column each.

    Args:
        results: the results dict.
        methods: method keys, in row order; keys absent from ``results`` are skipped.
        level: ``"scenarios"`` (the paper's columns) or ``"traverses"`` (one column each).
        columns: column names (default: all of ``level`` in protocol order).
        chance: append the blind-guess rows.

    Returns:
        The table as GitHub-flavoured markdown (no trailing newline).
    """
    ns = [int(n) for n in results["protocol"]["ns"]]
    if columns is None:
        columns = _columns(results, level)
    present = [k for k in methods if k in results["methods"]]
    lines = [
        "| Methods | N | " + " | ".join(columns) + " |",
        "|---|---:|" + "---:|" * len(columns),
    ]
    for key in present:
        label = _label(results, key)
        for i, n in enumerate(ns):
            cells = []
            for col in columns:
                v = _cell(results, key, level, col, n)
                best = max(
                    (x for k in present if (x := _cell(results, k, level, col, n)) is not None),
                    default=None,
                )
                s = _fmt(v)
                if v is not None and len(present) > 1 and best is not None and v >= best:
                    s = f"**{s}**"
                cells.append(s)
            lines.append(f"| {label if i == 0 else ''} | {n} | " + " | ".join(cells) + " |")
    if chance:
        ch = results["chance"][level]
        for i, n in enumerate(ns):
            cells = [_fmt(ch.get(col, {}).get(str(n))) for col in columns]
            lines.append(f"| {'Chance' if i == 0 else ''} | {n} | " + " | ".join(cells) + " |")
    counts = []
    for col in columns:
        nq = next(
            (
                results["methods"][k][level][col]["n_queries"]
                for k in present
                if col in results["methods"][k][level]
            ),
            None,
        )
        counts.append("-" if nq is None else str(nq))
    lines.append("| *queries* |  | " + " | ".join(counts) + " |")
    return "\n".join(lines)


def table_ii(results: dict[str, Any]) -> str:
    """The paper's Table II: the baselines and the cross-modal hybrid, per scenario."""
    return recall_table(results, TABLE_II_METHODS)


def table_iii(results: dict[str, Any]) -> str:
    """The paper's Table III: cross-modal retrieval only against hybrid, per scenario."""
    return recall_table(results, TABLE_III_METHODS)


def per_traverse_table(results: dict[str, Any]) -> str:
    """Every method, one column per traverse (``sunset1`` and ``sunset2`` separately)."""
    return recall_table(results, method_order(results["methods"]), level="traverses")


def error_table(results: dict[str, Any], level: str = "traverses") -> str | None:
    """Where the first answers go wrong: per method and column, the queries whose first
    answer is wrong and the median distance from the query to it (``errors @ error_m``), or
    None when ``results`` predate those fields."""
    present = [
        k
        for k in method_order(results["methods"])
        if any("errors" in b for b in results["methods"][k].get(level, {}).values())
    ]
    if not present:
        return None
    columns = _columns(results, level)
    lines = ["| Methods | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for key in present:
        cells = []
        for col in columns:
            b = results["methods"][key].get(level, {}).get(col) or {}
            n, m = b.get("errors"), b.get("error_m")
            if n is None:
                cells.append("-")
            elif m is not None and math.isfinite(m):
                cells.append(f"{n} @ {m:.0f} m")
            else:  # no wrong answer had a distance (none, or padding only)
                cells.append(f"{n}")
        lines.append(f"| {_label(results, key)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


CONFIDENCE_LABELS = {"retrieval": "Ours (retrieval)", "served": "Ours (as served)"}


def confidence_table(results: dict[str, Any]) -> str | None:
    """Per method and scenario: how well ``p_correct`` tells right from wrong (the
    ``confidence`` block; None without one)."""
    block = (results.get("confidence") or {}).get("methods")
    if not block:
        return None
    lines = [
        "| Methods | scenario | queries | right | PR-AUC | R@P99 | R@P100 | ECE | ECE (+ off-map) | "
        "Brier | AUROC (+ off-map) | off-map fixes (wrong) | kidnap: queries to fix (median, p90) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key, m in block.items():
        label = CONFIDENCE_LABELS.get(key, f"Ours (sequence {key.rsplit('_', 1)[-1]})")
        k = m.get("kidnap") or {}
        kid = (
            f"{k['queries_to_fix_median']:g}, {k['queries_to_fix_p90']:g}"
            if k.get("sessions")
            else "-"
        )
        for sc, r in m["scenarios"].items():
            off = r["off_map"]
            lines.append(
                f"| {label} | {sc} | {r['queries']} | {r['right']} | {_fmt(r['pr_auc'])} | "
                f"{_fmt(r['recall_at_p99'])} | {_fmt(r['recall_at_p100'])} | {_fmt(r['ece'])} | "
                f"{_fmt(r.get('ece_with_off_map', float('nan')))} | "
                f"{_fmt(r['brier'])} | {_fmt(r['auroc_with_off_map'])} | "
                f"{off['fixes']}/{off['queries']} ({off['false_fixes']}) | "
                f"{kid if sc == 'all' else ''} |"
            )
    return "\n".join(lines)


def map_scale_table(results: dict[str, Any], ns: Sequence[int] = (1, 10)) -> str | None:
    """Recall@N of the cross-modal rows against the paper's test-stretch database and against
    the whole route (the ``map_scale`` block), per scenario; None without the block."""
    block = results.get("map_scale")
    if not block:
        return None
    columns = list(block["protocol"]["scenarios"])
    sizes = {
        "stretch": results["protocol"]["database_size"],
        "route": block["protocol"]["database_size"],
    }
    lines = [
        "| Methods | database (images) | N | " + " | ".join(columns) + " |",
        "|---|---|---:|" + "---:|" * len(columns),
    ]
    for key in block["methods"]:
        for name, res in (("stretch", results), ("route", block)):
            if key not in res["methods"]:
                continue
            for n in ns:
                cells = [_fmt(_cell(res, key, "scenarios", c, n)) for c in columns]
                label = _label(block, key) if name == "stretch" and n == ns[0] else ""
                where = f"{name} ({sizes[name]})" if n == ns[0] else ""
                lines.append(f"| {label} | {where} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
