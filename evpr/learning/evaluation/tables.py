"""The paper's tables from an evaluation's results: markdown, JSON, and Recall@N curves.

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
from pathlib import Path
from typing import Any

from evpr.core.atomic import atomic_path, atomic_write_bytes, atomic_write_json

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
        "| Methods | scenario | queries | right | PR-AUC | R@P99 | R@P100 | ECE | Brier | "
        "AUROC (+ off-map) | off-map fixes (wrong) | kidnap: queries to fix (median, p90) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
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


def _head(results: dict[str, Any]) -> str:
    """The caption of the tables: the protocol in one paragraph."""
    p = results["protocol"]
    pooled: dict[str, list[str]] = {}
    for trav, sc in p["traverses"].items():
        pooled.setdefault(sc, []).append(trav)
    pooled_txt = "; ".join(f"{sc} = {' + '.join(t)}" for sc, t in pooled.items() if len(t) > 1)
    head = (
        f"Database: the `{p['split']}` split of `{p['database_traverse']}` "
        f"({p['database_size']} samples); queries: the `{p['split']}` split of every traverse; "
        f"correct within {p['radius_m']:g} m; Recall@N. "
        "Chance: the Recall@N of N blind guesses over the same queries (N = 1: the mean "
        "fraction of the database within the radius). Bold: best in the cell."
    )
    if pooled_txt:
        head += f" Scenario columns pool the queries of their traverses ({pooled_txt})."
    return head


def _table_iii_section(results: dict[str, Any]) -> list[str]:
    """Table III with its caption (none without the cross-modal rows)."""
    if "retrieval" not in results["methods"] and "hybrid" not in results["methods"]:
        return []
    k = results.get("rerank_k")
    sel = results.get("rerank_k_selection") or {}
    k_txt = f"K = {k}" + (f", {sel['how']}" if sel.get("how") else "") if k else ""
    cap = "### Table III: cross-modal retrieval only against hybrid re-ranking"
    parts = [cap + (f" ({k_txt})" if k_txt else ""), ""]
    fu = results.get("fusion") or {}
    if "fused" in results["methods"] and fu:
        parts += [
            f"The hybrid re-orders the top K by the classifier's logit (the paper); the fused "
            f"score re-orders the top {fu['depth']} by logit - {fu['distance_weight']:g} x "
            "the squared descriptor distance, depth and weight chosen on val.",
            "",
        ]
    fe = results.get("fusion_edges") or {}
    if "fused_edges" in results["methods"] and fe:
        parts += [
            f"The edge check adds each candidate's edge cost e (the mean distance, in "
            f"pixels, from its image's edges to the query's events; evpr.events.edges): "
            f"the top {fe['depth']} by logit - {fe['distance_weight']:g} x (distance + "
            f"{fe['edge_weight']:g} x e), depth and weights chosen on val.",
            "",
        ]
    return parts + [table_iii(results), ""]


def _sequence_section(results: dict[str, Any]) -> list[str]:
    seq = sequence_methods(results)
    if not seq:
        return []
    info = results.get("sequence") or {}
    return [
        "### Sequence matching and temporal-window ensembles",
        "",
        f"Each traverse's queries in time order; a sequence-L row ranks query n by "
        f"{info.get('method', 'sequence')} matching over queries n-L+1..n (fewer at the "
        f"traverse's start), over each query's top {info.get('depth', '-')} retrieval "
        "candidates (docs/sequences.md).",
        "",
        recall_table(results, seq),
        "",
    ]


def _confidence_section(results: dict[str, Any]) -> list[str]:
    conf = confidence_table(results)
    if not conf:
        return []
    return [
        "### Confidence: p_correct and fixes",
        "",
        "The checkpoint's calibrators (fitted on val) on this split: PR-AUC, recall at 99 % "
        "and 100 % precision (of all queries), ECE and Brier of p_correct on the queries "
        "on the map; AUROC of right answers against wrong or off-map ones (each query "
        "against the database without its half of the stretch); the off-map queries that "
        "get a fix at the served threshold (of them wrong); kidnapped sessions' queries "
        "until the sequence fix is right again (docs/confidence.md).",
        "",
        conf,
        "",
    ]


def _map_scale_section(results: dict[str, Any]) -> list[str]:
    scale = map_scale_table(results)
    if not scale:
        return []
    return [
        "### Map scale: the whole route as the database",
        "",
        "The same queries against the whole daytime traverse (every split: the route a "
        "robot's map holds) instead of the paper's test stretch: a query must also beat "
        "the look-alikes of the train and val stretches (docs/results.md, Map scale).",
        "",
        scale,
        "",
    ]


def _errors_section(results: dict[str, Any]) -> list[str]:
    errors = error_table(results)
    if not errors:
        return []
    return [
        "### Where the first answers are wrong",
        "",
        "Per traverse: the queries whose first answer is wrong, @ the median distance from "
        "the query to that answer. Near misses lie just beyond the radius; look-alikes "
        "elsewhere on the route hundreds of metres away. Recall@K - Recall@1 is what "
        "re-ranking the top K can at most recover.",
        "",
        errors,
        "",
    ]


def markdown_report(results: dict[str, Any]) -> str:
    """Table II, Table III, the sequence, confidence and map-scale tables and the
    per-traverse table with their captions, as markdown."""
    parts = [_head(results), "", "### Table II: methods by scenario", "", table_ii(results), ""]
    parts += _table_iii_section(results)
    parts += _sequence_section(results)
    parts += _confidence_section(results)
    parts += _map_scale_section(results)
    parts += ["### Per traverse", "", per_traverse_table(results), ""]
    parts += _errors_section(results)
    return "\n".join(parts)


def write_json(results: dict[str, Any], path: Path) -> Path:
    """Write ``results`` as indented JSON (atomically)."""
    return atomic_write_json(path, results, indent=2, newline=True)


def write_markdown(results: dict[str, Any], path: Path) -> Path:
    """Write :func:`markdown_report` (atomically)."""
    return atomic_write_bytes(path, (markdown_report(results) + "\n").encode())


def plot_curves(results: dict[str, Any], path: Path) -> Path:
    """A PNG of Recall@N against N, one panel per scenario, one line per method + chance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [int(n) for n in results["protocol"]["ns"]]
    scenarios = results["protocol"]["scenarios"]
    cols = min(3, max(1, len(scenarios)))
    rows = math.ceil(len(scenarios) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    keys = method_order(results["methods"])
    for ax, sc in zip(axes.flat, scenarios, strict=False):
        for key in keys:
            m = results["methods"][key]
            if sc not in m["scenarios"]:
                continue
            ys = [m["scenarios"][sc]["recall"].get(str(n), float("nan")) for n in ns]
            ax.plot(ns, ys, marker="o", ms=3, label=m.get("label", key))
        ch = results["chance"]["scenarios"].get(sc, {})
        ax.plot(ns, [ch.get(str(n), float("nan")) for n in ns], "k--", lw=1, label="chance")
        ax.set_title(sc)
        ax.set_xlabel("N")
        ax.set_ylabel("Recall@N")
        ax.set_ylim(0, 1.02)
        ax.set_xticks(ns)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(scenarios) :]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(6, len(labels)), frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path = Path(path)
    with atomic_path(path, suffix=path.suffix) as tmp:  # savefig reads the format from it
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path
