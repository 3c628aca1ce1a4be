"""The demo's confidence checks over HTTP: does ``p_correct`` tell a right fix from a wrong one?

- the replays' answers (retrieval, hybrid, sequence) scored by the precision metrics of
  :func:`evpr.confidence.confidence_report` (a right answer: the estimate within 35 m);
- **off the map**: train-stretch queries of every traverse sent to the test-stretch index, so
  the right place is not in it: how many still get a fix;
- **kidnap**: one session per traverse runs the first half of the test stretch, then jumps back
  to its start: queries until the sequence fix is right again, and false fixes meanwhile.

The results form ``report.json``'s ``calibration`` block (docs/confidence.md).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from evpr.confidence.fitting import OFF_MAP_SHARE, off_map_weight
from evpr.confidence.metrics import auroc, confidence_report, expected_calibration_error
from evpr.core.geo import MATCH_RADIUS_M, distance_m
from evpr.datasets.format import Dataset
from evpr.events.types import EventStream

log = logging.getLogger("evpr.demo")

#: Train-stretch queries per traverse sent off the map (evenly spaced along the stretch).
OFF_MAP_PER_TRAVERSE = 20
#: The kidnap: the session runs to this share of the stretch, then restarts at its start for
#: this many queries.
KIDNAP_AT, KIDNAP_AFTER = 0.5, 30


def _events(archive, sample, window_us: int = 25_000):
    return archive.event_window(sample.t_us, window_us)


def replay_off_map(dataset: Path, url: str, rerank: bool) -> list[dict]:
    """``p_correct``, fix and rightness of train-stretch queries sent to the test index."""
    from evpr.client import Localizer, LocalizerError

    ds = Dataset.open(dataset)
    out = []
    with Localizer(url) as client:
        for trav in ds.traverses:
            samples = ds.samples(trav, split="train")
            pick = np.linspace(0, len(samples) - 1, min(OFF_MAP_PER_TRAVERSE, len(samples)))
            archive = ds.events(trav)
            for i in np.unique(pick.astype(int)):
                s = samples[i]
                try:
                    res = client.localize(_events(archive, s), t_end_us=s.t_us, rerank=rerank)
                except LocalizerError as exc:
                    log.warning("off-map %s sample %d: %s", trav, s.index, exc)
                    continue
                d = distance_m(s.lat, s.lon, res.location.lat, res.location.lon)
                out.append(
                    {
                        "p_correct": res.location.p_correct,
                        "confidence": float(res.location.confidence),
                        "fix": bool(res.fix.fix),
                        "right": bool(d <= MATCH_RADIUS_M),
                    }
                )
    return out


def replay_kidnap(dataset: Path, url: str, sequence: int, rerank: bool) -> dict:
    """Per traverse, one session kidnapped back to the start of the test stretch (module
    doc); queries to a right fix after the jump and the false fixes on the way."""
    from evpr.client import Localizer

    ds = Dataset.open(dataset)
    after, false_fixes, answers, never = [], 0, 0, 0
    with Localizer(url) as client:
        for trav in ds.traverses:
            samples = sorted(ds.samples(trav, split="test"), key=lambda s: s.t_us)
            cut = int(KIDNAP_AT * len(samples))
            if cut < sequence:
                continue
            archive = ds.events(trav)
            session = f"kidnap-{trav}-{time.time_ns()}"
            t_shift, post = 0, []
            for j, s in enumerate(samples[:cut] + samples[:KIDNAP_AFTER]):
                if j == cut:  # the session's clock goes on (1 s later): a jump in place
                    t_shift = samples[cut - 1].t_us + 1_000_000 - samples[0].t_us
                ev = _events(archive, s)
                if t_shift:
                    ev = EventStream(_shifted(ev.events, t_shift), ev.width, ev.height)
                res = client.localize(
                    ev, t_end_us=s.t_us + t_shift, rerank=rerank, session=session,
                    sequence=sequence,
                )  # fmt: skip
                if j >= cut:
                    seq = res.sequence
                    d = distance_m(s.lat, s.lon, seq.lat, seq.lon)
                    post.append((bool(seq.fix.fix), bool(d <= MATCH_RADIUS_M)))
            good = [k for k, (f, r) in enumerate(post) if f and r]
            n = good[0] + 1 if good else len(post)
            never += not good
            after.append(n)
            false_fixes += sum(f and not r for f, r in post[:n])
            answers += n
    if not after:
        return {"sessions": 0}
    return {
        "sessions": len(after),
        "queries_to_fix": after,
        "queries_to_fix_median": float(np.median(after)),
        "queries_to_fix_p90": float(np.percentile(after, 90)),
        "never_recovered": never,
        "false_fixes": false_fixes,
        "false_fix_rate": false_fixes / max(answers, 1),
    }


def _shifted(events: np.ndarray, dt_us: int) -> np.ndarray:
    out = events.copy()
    out["t"] = out["t"] + int(dt_us)
    return out


def _pooled(rep: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    ans = [a for t in rep["traverses"].values() for a in t.get("answers", [])]
    if not ans or any(a["p_correct"] is None for a in ans):
        return None
    p = np.array([a["p_correct"] for a in ans], dtype=np.float64)
    return p, np.array([a["right"] for a in ans]), np.array([a["fix"] for a in ans])


def calibration_block(report: dict, off_map: dict[str, list[dict]], kidnap: dict) -> dict:
    """``report.json``'s ``calibration``: per replay the metrics of its ``p_correct``, the
    off-map queries' fixes, and the kidnap recovery."""
    out: dict = {"methods": {}, "kidnap": kidnap}
    for name in ("retrieval", "hybrid", "sequence"):
        pooled = _pooled(report[name])
        if pooled is None:
            out["methods"][name] = {"why": "the answers carry no p_correct (uncalibrated models)"}
            continue
        p, y, fix = pooled
        r = confidence_report(p, y)
        r["fixes"], r["fix_precision"] = int(fix.sum()), float(y[fix].mean()) if fix.any() else None
        r["per_traverse_recall_at_p99"] = {}
        for trav, t in report[name]["traverses"].items():
            tp = np.array([a["p_correct"] for a in t["answers"]], dtype=np.float64)
            ty = np.array([a["right"] for a in t["answers"]])
            r["per_traverse_recall_at_p99"][trav] = confidence_report(tp, ty)["recall_at_p99"]
        off = off_map.get(name) or []
        if off and all(a["p_correct"] is not None for a in off):
            op = np.array([a["p_correct"] for a in off])
            of = np.array([a["fix"] for a in off])
            oy = np.array([a["right"] for a in off])
            r["off_map"] = {
                "queries": len(off),
                "fixes": int(of.sum()),
                "false_fix_rate": float((of & ~oy).mean()),
                "p_correct_median": float(np.median(op)),
            }
            r["auroc_with_off_map"] = auroc(np.concatenate([p, op]), np.concatenate([y, oy]))
            is_off = np.r_[np.zeros(len(p), bool), np.ones(len(op), bool)]
            r["ece_with_off_map"] = expected_calibration_error(
                np.concatenate([p, op]),
                np.concatenate([y, oy]),
                weight=off_map_weight(is_off, OFF_MAP_SHARE),
            )
            # the old confidence on the same answers, for comparison
            conf = [a["confidence"] for t in report[name]["traverses"].values()
                    for a in t["answers"]] + [a["confidence"] for a in off]  # fmt: skip
            r["confidence_auroc_with_off_map"] = auroc(np.array(conf), np.concatenate([y, oy]))
        out["methods"][name] = r
    return out


def format_calibration(block: dict) -> str:
    """Lines for the demo's printout."""
    lines = []
    for name, r in block["methods"].items():
        if "why" in r:
            lines.append(f"{name}: {r['why']}")
            continue
        off = r.get("off_map")
        off_txt = (
            f", off the map {off['fixes']}/{off['queries']} fixes"
            f" (AUROC with them {r['auroc_with_off_map']:.3f}; the old confidence's "
            f"{r['confidence_auroc_with_off_map']:.3f})"
            if off
            else ""
        )
        lines.append(
            f"{name}: p_correct AUROC {r['auroc']:.3f}, recall at 99 % precision "
            f"{r['recall_at_p99']:.2f} (100 %: {r['recall_at_p100']:.2f}), PR-AUC "
            f"{r['pr_auc']:.3f}, ECE {r['ece']:.3f}"
            + (f" ({r['ece_with_off_map']:.3f} with off-map)" if "ece_with_off_map" in r else "")
            + f", Brier {r['brier']:.3f}; {r['fixes']} fixes "
            f"at precision {r['fix_precision'] if r['fix_precision'] is not None else float('nan'):.3f}"
            + off_txt
        )
    k = block.get("kidnap") or {}
    if k.get("sessions"):
        lines.append(
            f"kidnap ({k['sessions']} sessions): a right sequence fix again after a median of "
            f"{k['queries_to_fix_median']:g} queries (p90 {k['queries_to_fix_p90']:g}), false "
            f"fixes on the way {k['false_fixes']} ({k['false_fix_rate']:.1%})"
        )
    return "\n".join(lines)
