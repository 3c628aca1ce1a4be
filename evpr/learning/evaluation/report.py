"""An evaluation's report: the tables of :mod:`evpr.learning.evaluation.tables` with their
captions as markdown (``tables.md``), the results as JSON (``results.json``) and the Recall@N
curves as a PNG (``recall_curves.png``), each written atomically."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from evpr.core.atomic import atomic_path, atomic_write_bytes, atomic_write_json
from evpr.learning.evaluation.tables import (
    confidence_table,
    error_table,
    map_scale_table,
    method_order,
    per_traverse_table,
    recall_table,
    sequence_methods,
    table_ii,
    table_iii,
)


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


def _captioned(title: str, caption: str, table: str | None) -> list[str]:
    """A section's lines: its title, caption and table (none without the table)."""
    if not table:
        return []
    return [f"### {title}", "", caption, "", table, ""]


def _sequence_section(results: dict[str, Any]) -> list[str]:
    seq = sequence_methods(results)
    if not seq:
        return []
    info = results.get("sequence") or {}
    return _captioned(
        "Sequence matching and temporal-window ensembles",
        f"Each traverse's queries in time order; a sequence-L row ranks query n by "
        f"{info.get('method', 'sequence')} matching over queries n-L+1..n (fewer at the "
        f"traverse's start), over each query's top {info.get('depth', '-')} retrieval "
        "candidates (docs/sequences.md).",
        recall_table(results, seq),
    )


def _confidence_section(results: dict[str, Any]) -> list[str]:
    return _captioned(
        "Confidence: p_correct and fixes",
        "The checkpoint's calibrators (fitted on val) on this split: PR-AUC, recall at 99 % "
        "and 100 % precision (of all queries), ECE and Brier of p_correct on the queries "
        "on the map, and the ECE with the off-map queries weighted to the prior share the "
        "calibrators were fitted for; AUROC of right answers against wrong or off-map ones "
        "(each query against the database without its half of the stretch); the off-map "
        "queries that get a fix at the served threshold (of them wrong); kidnapped sessions' "
        "queries until the sequence fix is right again (docs/confidence.md).",
        confidence_table(results),
    )


def _map_scale_section(results: dict[str, Any]) -> list[str]:
    return _captioned(
        "Map scale: the whole route as the database",
        "The same queries against the whole daytime traverse (every split: the route a "
        "robot's map holds) instead of the paper's test stretch: a query must also beat "
        "the look-alikes of the train and val stretches (docs/results.md, Map scale).",
        map_scale_table(results),
    )


def _errors_section(results: dict[str, Any]) -> list[str]:
    return _captioned(
        "Where the first answers are wrong",
        "Per traverse: the queries whose first answer is wrong, @ the median distance from "
        "the query to that answer. Near misses lie just beyond the radius; look-alikes "
        "elsewhere on the route hundreds of metres away. Recall@K - Recall@1 is what "
        "re-ranking the top K can at most recover.",
        error_table(results),
    )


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
