"""The demo's report: retrieval and hybrid Recall@N side by side, with the chance level."""

from __future__ import annotations

import numpy as np
import pytest

from evpr.demo.run import chance_r1, format_report


def _rep(r1: float) -> dict:
    t = {
        "queries": 4,
        "recall@1": r1,
        "recall@5": 1.0,
        "recall@10": 1.0,
        "latency_ms_p50": 10.0,
        "latency_ms_p95": 20.0,
    }
    return {"traverses": {"daytime": t, "night": t}, "latency_ms_p50": 10.0, "latency_ms_p95": 20.0}


def test_format_report_shows_both_methods():
    text = format_report(
        {"retrieval": _rep(0.5), "hybrid": _rep(0.25), "rerank_depth": 5, "chance_r1": 0.07}
    )
    assert "| night | 4 | 0.50 | 1.00 | 1.00 | 0.25 | 1.00 | 1.00 | 10.0 | 20.0 |" in text
    assert "retrieval 0.50, hybrid 0.25 (re-ranking the top 5 by logit); chance ~0.07" in text
    assert "service's default" not in text  # not known: not printed
    fused = {"retrieval": _rep(0.5), "hybrid": _rep(0.6), "rerank_depth": 10, "chance_r1": 0.07}
    text = format_report({**fused, "rerank_distance_weight": 8.0})
    assert "hybrid 0.60 (re-ranking the top 10 by logit - 8 x distance)" in text


def test_format_report_says_which_the_service_returns_by_default():
    rep = {"retrieval": _rep(0.5), "hybrid": _rep(0.25), "rerank_depth": 5, "chance_r1": 0.07}
    head = "the service's default (POST /localize without `rerank`): "
    text = format_report({**rep, "default_rerank": False, "default_rerank_from": "model.json"})
    assert head + "retrieval order: re-ranking did not beat it on val in training" in text
    text = format_report({**rep, "default_rerank": True, "default_rerank_from": "model.json"})
    assert head + "hybrid: re-ranking beat the retrieval order on val in training" in text
    text = format_report({**rep, "default_rerank": True, "default_rerank_from": "fallback"})
    assert head + "hybrid: the models do not say whether re-ranking helps" in text
    text = format_report(
        {**rep, "default_rerank": False, "default_rerank_from": "EVPR_DEFAULT_RERANK"}
    )
    assert head + "retrieval order: set by EVPR_DEFAULT_RERANK" in text
    rt = {"backend": "openvino", "precision": "int8", "how": "recorded at export on this CPU"}
    text = format_report({**rep, "runtime": rt})
    assert "inference: openvino/int8 (recorded at export on this CPU; docs/runtime.md)" in text


def test_chance_r1(tiny_dataset):
    c = chance_r1(tiny_dataset)
    assert 0.0 < c < 1.0 and np.isfinite(c)


def test_format_report_shows_the_sequence_block():
    seq = {**_rep(0.75), "length": 5, "method": "seqslam", "costs": "fused"}
    rep = {"retrieval": _rep(0.5), "hybrid": _rep(0.25), "sequence": seq, "rerank_depth": 5}
    text = format_report({**rep, "chance_r1": 0.07})
    assert "| hybrid R@1 | R@5 | R@10 | sequence 5 R@1 | R@5 | R@10 | p50 ms |" in text
    assert "| night | 4 | 0.50 | 1.00 | 1.00 | 0.25 | 1.00 | 1.00 | 0.75 | 1.00 | 1.00 |" in text
    assert "sequence 5 (one session per traverse, seqslam, fused costs) 0.75, p50 10.0 ms" in text


def test_replay_in_a_session_scores_the_sequence(tiny_dataset, tiny_models, tiny_index):
    """The demo's replay over HTTP, in one session per traverse: the sequence block's figures
    are the sequence estimates' (length 1: exactly the single-burst figures)."""
    from evpr.demo.run import replay
    from service.runner import start_server

    data, models, index = tiny_dataset, tiny_models, tiny_index
    with start_server(index, models, env={"EVPR_ORT_THREADS": "1"}) as server:
        single = replay(data, server.url, rerank=False)
        one = replay(data, server.url, rerank=False, sequence=1)
        three = replay(data, server.url, rerank=False, sequence=3)
    assert one["length"] == 1 and three["length"] == 3
    assert three["costs"] == "distance"  # not re-ranked: the answers matched on distances
    assert "costs" not in single
    for trav, block in single["traverses"].items():
        for n in (1, 5, 10):
            assert one["traverses"][trav][f"recall@{n}"] == block[f"recall@{n}"]
        assert three["traverses"][trav]["errors"] == 0
        assert three["traverses"][trav]["answered"] == block["answered"]


def test_the_calibration_block_over_http(tiny_dataset, tiny_models, tiny_index):
    """The demo's confidence checks against a live service: every replayed answer carries
    p_correct; off-map queries (train stretch to the test index) and the kidnap recovery are
    measured; the block and its printout hold the precision metrics."""
    from evpr.demo.calibration import (
        calibration_block,
        format_calibration,
        replay_kidnap,
        replay_off_map,
    )
    from evpr.demo.run import replay
    from service.runner import start_server

    data, models, index = tiny_dataset, tiny_models, tiny_index
    with start_server(index, models, env={"EVPR_ORT_THREADS": "1"}) as server:
        report = {
            "retrieval": replay(data, server.url, rerank=False),
            "hybrid": replay(data, server.url, rerank=True),
            "sequence": replay(data, server.url, rerank=False, sequence=2),
        }
        off = {"retrieval": replay_off_map(data, server.url, rerank=False)}
        kidnap = replay_kidnap(data, server.url, sequence=2, rerank=False)
    block = calibration_block(report, off, kidnap)
    for name in ("retrieval", "hybrid", "sequence"):
        r = block["methods"][name]
        assert 0 <= r["pr_auc"] <= 1 and 0 <= r["ece"] <= 1 and "recall_at_p99" in r
    assert block["methods"]["retrieval"]["off_map"]["queries"] == len(off["retrieval"]) > 0
    assert 0 <= block["methods"]["retrieval"]["ece_with_off_map"] <= 1
    assert kidnap["sessions"] >= 1 and kidnap["queries_to_fix_median"] >= 1
    text = format_calibration(block)
    assert "recall at 99 % precision" in text and "kidnap" in text


def test_a_route_of_another_seed_is_not_reused(tmp_path):
    """``--seed`` with a cached route of another seed is an error naming both, not a demo that
    silently skips every stage on the wrong route; ``--overwrite`` or the same seed pass."""
    import json

    from evpr.core.errors import EvprError
    from evpr.demo.run import _check_route_seed

    ds = tmp_path / "data" / "dataset.json"
    _check_route_seed(ds, 2, overwrite=False)  # nothing there yet
    ds.parent.mkdir()
    ds.write_text(json.dumps({"provenance": {"seed": 0}}))
    _check_route_seed(ds, 0, overwrite=False)
    _check_route_seed(ds, 2, overwrite=True)
    with pytest.raises(EvprError, match="seed 0, not 2"):
        _check_route_seed(ds, 2, overwrite=False)


def test_the_map_scale_block_over_http(tiny_dataset, tiny_models, tmp_path):
    """The demo's map-scale replay: an index of every daytime image (all splits), the same
    test queries, retrieval, hybrid and sequence figures, and their printed line."""
    from evpr.datasets.format import Dataset
    from evpr.demo.map_scale import format_map_scale, replay_map_scale

    ds = Dataset.open(tiny_dataset)
    block = replay_map_scale(tiny_dataset, tiny_models, tmp_path / "route", False, sequence=2)
    assert block["database_size"] == len(ds.samples("daytime"))
    assert len({s.split for s in ds.samples("daytime")}) == 3  # train, val and test images
    for name in ("retrieval", "hybrid", "sequence"):
        for trav, t in block[name]["traverses"].items():
            assert t["queries"] == len(ds.samples(trav, "test")) and t["errors"] == 0
    assert block["sequence"]["length"] == 2
    stretch = {"traverses": {t: {"recall@1": 1.0} for t in block["hybrid"]["traverses"]}}
    report = {"retrieval": stretch, "hybrid": stretch, "map_scale": {**block, "stretch_size": 9}}
    line = format_map_scale(report)
    assert f"the database 9 -> {len(ds.samples('daytime'))} images" in line
    assert "retrieval 1.00 -> " in line and "sequence 2 " in line
