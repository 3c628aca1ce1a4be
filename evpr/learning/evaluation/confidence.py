"""``evpr evaluate``'s confidence block: is ``p_correct`` right, and does a fix mean right?

On the evaluated split (test), with the checkpoint's calibrators (fitted on val by the
re-ranker stage: nothing here is fitted), per method (retrieval order, the served re-ranking,
sequence L) and per scenario:

- the field's precision metrics of ``p_correct`` over the queries on the map (PR curve, PR-AUC,
  recall at 99 % and 100 % precision, ECE, Brier; :func:`evpr.confidence.confidence_report`);
- **off the map**: every query against the database without the half of the stretch it lies
  in (:mod:`evpr.confidence.fitting`), and the share of them that still get a fix at the
  served threshold; the AUROC of right answers against wrong or off-map ones; and the ECE over
  the queries on and off the map, the off-map ones weighted to the prior share the
  calibrator was fitted for (``p_correct`` is the probability of a right answer when that
  share of the queries come from off the map: on the map alone it is under-confident by
  design);
- **kidnap recovery** (sequences): sessions that jump along the route between two queries;
  how many queries until the fix is right again, and the false fixes on the way.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from evpr.confidence.calibrator import Calibrator
from evpr.confidence.fitting import OFF_MAP_SHARE, burst_examples, off_map_weight
from evpr.confidence.metrics import auroc, confidence_report, expected_calibration_error
from evpr.confidence.ranked import Database, Policy, RankedSplit
from evpr.confidence.sessions import (
    KIDNAPS,
    kidnapped_rows,
    run_session,
    sequence_costs_of,
    sequence_examples,
)


def _report(
    cal: Calibrator, x: np.ndarray, y: np.ndarray, off: np.ndarray, scen: np.ndarray, order
) -> dict[str, Any]:
    """Per scenario and pooled (``all``): on-map metrics, off-map fixes, AUROC with them."""
    p = cal.predict(x) if len(x) else np.zeros(0)
    t = cal.threshold
    out: dict[str, Any] = {"threshold": t, "scenarios": {}}
    for name in [*order, "all"]:
        m = np.ones(len(y), bool) if name == "all" else scen == name
        on, offm = m & ~off, m & off
        if not on.any():
            continue
        r = confidence_report(p[on], y[on], t, curve=name == "all")
        fixed = p[offm] >= (t if t is not None else 0.0)
        r["off_map"] = {
            "queries": int(offm.sum()),
            "fixes": int(fixed.sum()),
            "false_fixes": int((fixed & ~y[offm]).sum()),
            "false_fix_rate": float((fixed & ~y[offm]).mean()) if offm.any() else float("nan"),
        }
        r["auroc_with_off_map"] = auroc(p[m], y[m] & ~off[m])
        share = float(cal.info.get("off_map_share", OFF_MAP_SHARE))
        r["ece_with_off_map"] = expected_calibration_error(
            p[m], y[m] & ~off[m], weight=off_map_weight(off[m], share)
        )
        out["scenarios"][name] = r
    return out


def _scenarios(splits: dict[str, RankedSplit], scenario_of: dict[str, str], counts) -> np.ndarray:
    return np.concatenate(
        [np.full(n, scenario_of[t]) for t, n in zip(splits, counts, strict=True)]
    ).astype(object)


def kidnap_recovery(
    splits: dict[str, RankedSplit],
    db: Database,
    cal: Calibrator,
    policy: Policy,
    method: str,
    fused: bool,
    length: int,
) -> dict[str, Any]:
    """Queries after each kidnap until the sequence fix is right again (median, p90; a session
    that never recovers counts its queries after the jump), and the false fixes meanwhile."""
    after, false_fixes, answers, never = [], 0, 0, 0
    for sp in splits.values():
        by_time = [int(i) for i in np.argsort(sp.query_t_s, kind="stable")]
        cost = sequence_costs_of(sp, policy, fused)
        for a, b in KIDNAPS:
            rows, cut = kidnapped_rows(by_time, a, b, length)
            if not rows:
                continue
            x, y = run_session(sp, db, rows, cost, length, method)
            fix = cal.predict(x) >= cal.threshold
            post_fix, post_y = fix[cut:], y[cut:]
            good = np.flatnonzero(post_fix & post_y)
            n = int(good[0]) + 1 if len(good) else len(post_y)
            never += not len(good)
            after.append(n)
            false_fixes += int((post_fix[:n] & ~post_y[:n]).sum())
            answers += n
    if not after:
        return {"sessions": 0}
    return {
        "sessions": len(after),
        "kidnaps": [list(k) for k in KIDNAPS],
        "queries_to_fix_median": float(np.median(after)),
        "queries_to_fix_p90": float(np.percentile(after, 90)),
        "never_recovered": never,
        "false_fixes": false_fixes,
        "false_fix_rate": false_fixes / max(answers, 1),
    }


def confidence_results(
    calibration: dict[str, Any] | None,
    splits: dict[str, RankedSplit],
    db: Database,
    scenario_of: dict[str, str],
    scenarios: list[str],
    lengths: list[int],
    method: str = "seqslam",
    fused: bool = False,
) -> dict[str, Any]:
    """The ``confidence`` block of ``results.json`` (module doc); ``{"why": ...}`` without
    the checkpoint's calibrators."""
    from evpr.confidence.served import Calibration

    cals = Calibration.from_block(calibration)
    if cals.reason:
        return {"why": cals.reason}
    out: dict[str, Any] = {"how": __doc__.split("\n\n")[1].strip(), "methods": {}}
    listed = list(splits.values())
    for name, cal, rerank in (("retrieval", cals.retrieval, False), ("served", cals.rerank, True)):
        if cal is None:
            continue
        policy = Policy(**cal.info["policy"])
        per = [burst_examples([sp], db, policy, rerank) for sp in listed]
        x, y, off = (np.concatenate([e[i] for e in per]) for i in range(3))
        scen = _scenarios(splits, scenario_of, [len(e[1]) for e in per])
        out["methods"][name] = _report(cal, x, y, off, scen, scenarios)
    key = f"{method}_{'fused' if fused else 'distance'}"
    cal = cals.sequence.get(key)
    if cal is not None:
        policy = Policy(**cal.info["policy"])
        for length in lengths:
            per = [
                sequence_examples([sp], db, policy, method, fused, lengths=(length,), kidnaps=False)
                for sp in listed
            ]
            x, y, off = (np.concatenate([e[i] for e in per]) for i in range(3))
            scen = _scenarios(splits, scenario_of, [len(e[1]) for e in per])
            rep = _report(cal, x, y, off, scen, scenarios)
            rep["kidnap"] = kidnap_recovery(splits, db, cal, policy, method, fused, length)
            out["methods"][f"sequence_{length}"] = rep
    return out
