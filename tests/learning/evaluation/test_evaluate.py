"""End to end: ``evaluate.main`` and ``evpr evaluate`` on the session's tiny route and checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from evpr.core.errors import EvprError, ModelError
from evpr.datasets.format import Dataset
from evpr.learning.evaluation import protocol as P
from evpr.learning.evaluation.evaluate import main, resolve_checkpoint


@pytest.fixture(scope="module")
def baselines(tmp_path_factory):
    """Untrained single-modality checkpoints of the tiny preset (only the plumbing is tested)."""
    from evpr.learning.model.checkpoint import save_checkpoint
    from evpr.learning.model.config import get_preset
    from evpr.learning.model.network import CrossModalNet

    d = tmp_path_factory.mktemp("baselines")
    out = {}
    torch.manual_seed(0)
    for role, mod in {"rgb": "rgb", "aps": "aps", "events": "event"}.items():
        net = CrossModalNet(get_preset("tiny", query_modality=mod, database_modality=mod))
        out[role] = save_checkpoint(d / f"{role}.pt", net)
    return out


@pytest.fixture(scope="module")
def evaluated(tiny_dataset, tiny_checkpoint, baselines, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "all"
    ckpts = {"cross_modal": tiny_checkpoint, **baselines}
    return main(tiny_dataset, ckpts, out, device="cpu")


def _recalls(block):
    return [block["recall"][str(n)] for n in P.RECALL_NS]


def test_outputs_written(evaluated):
    assert sorted(p.name for p in evaluated.iterdir()) == [
        "recall_curves.png",
        "results.json",
        "tables.md",
    ]
    md = (evaluated / "tables.md").read_text()
    for title in (
        "Table II",
        "Table III",
        "Per traverse",
        "Ours (hybrid)",
        "RGB (DAVIS)",
        "Chance",
    ):
        assert title in md
    assert (evaluated / "recall_curves.png").stat().st_size > 10_000


def tiny_checkpoint_path(res: dict) -> str:
    return res["checkpoints"]["cross_modal"]["path"]


def test_protocol_counts_and_values(evaluated, tiny_dataset):
    res = json.loads((evaluated / "results.json").read_text())
    ds = Dataset.open(tiny_dataset)
    db = ds.samples("daytime", "test")
    assert res["protocol"]["database_size"] == len(db)
    assert set(res["methods"]) == {
        "rgb", "aps", "events", "retrieval", "hybrid", "fused", "fused_edges", "served"
    }  # fmt: skip
    # "served": the depth and weight the checkpoint chose, as the service re-ranks by default
    metrics = torch.load(tiny_checkpoint_path(res), weights_only=False)["metrics"]
    assert res["served"]["depth"] == metrics["best_rerank_k"]
    assert res["served"]["distance_weight"] == float(metrics["rerank_distance_weight"] or 0.0)
    assert res["rerank_k"] >= 1 and "val" in res["rerank_k_selection"]["how"]
    # the fused score's depth and weight are chosen on val too, from the grid (w = 0: the
    # classifier's order, then equal to the hybrid at that depth)
    from evpr.core.scoring import DISTANCE_WEIGHTS

    fu = res["fusion"]
    assert fu["distance_weight"] in DISTANCE_WEIGHTS and "val" in fu["how"]
    table = fu["val_mean_recall_at_1"]
    assert table[str(fu["distance_weight"])][str(fu["depth"])] == max(
        v for row in table.values() for v in row.values()
    )
    db_ll = np.array([[s.lat, s.lon] for s in db])
    for t in ds.traverses:
        q = ds.samples(t, "test")
        block = res["methods"]["hybrid"]["traverses"][t]
        assert block["n_queries"] + block["n_unanswerable"] == len(q)
        # chance straight from the positions
        q_ll = np.array([[s.lat, s.lon] for s in q])
        pos = P.ground_truth(q_ll, db_ll)
        want = pos[pos.any(axis=1)].mean(axis=1).mean()
        assert res["chance"]["traverses"][t]["1"] == pytest.approx(want)
    for m in res["methods"].values():
        for block in m["scenarios"].values():
            r = _recalls(block)
            assert all(0.0 <= x <= 1.0 for x in r)
            assert r == sorted(r)  # Recall@N never decreases with N
    # scenario columns pool traverses: sunset1 + sunset2 -> sunset
    sc = res["protocol"]["traverses"]
    assert all(sc[t] == P.scenario_of(t) for t in sc)
    for name in res["protocol"]["scenarios"]:
        n = sum(
            res["methods"]["retrieval"]["traverses"][t]["n_queries"] for t in sc if sc[t] == name
        )
        assert res["methods"]["retrieval"]["scenarios"][name]["n_queries"] == n


def test_skip_existing_then_cli_with_fixed_k(evaluated, tiny_dataset, tiny_checkpoint, capsys):
    before = (evaluated / "results.json").stat().st_mtime_ns
    assert main(tiny_dataset, tiny_checkpoint, evaluated) == evaluated
    assert (evaluated / "results.json").stat().st_mtime_ns == before

    from evpr.cli import main as cli

    out = evaluated.parent / "k5"
    argv = ["evaluate", "--dataset", str(tiny_dataset), "--cross-modal", str(tiny_checkpoint)]
    fixed = ["--rerank-k", "5", "--device", "cpu", "--no-map-scale"]
    assert cli([*argv, "--out", str(out), *fixed]) == 0
    assert "Table III" in capsys.readouterr().out
    res = json.loads((out / "results.json").read_text())
    assert res["rerank_k"] == 5
    assert "map_scale" not in res and "Map scale" not in (out / "tables.md").read_text()
    assert set(res["methods"]) - {"fused", "fused_edges"} == {"retrieval", "hybrid", "served"}
    # a given K: the fused row uses the checkpoint's own weight, when it chose one
    w = torch.load(tiny_checkpoint, weights_only=False)["metrics"]["rerank_distance_weight"]
    assert ("fused" in res["methods"]) == (w > 0)
    if w > 0:
        assert res["fusion"]["depth"] == 5 and res["fusion"]["distance_weight"] == w
    # re-ranking the top 5 leaves the set of the first N >= 5 unchanged
    for sc, block in res["methods"]["hybrid"]["scenarios"].items():
        retr = res["methods"]["retrieval"]["scenarios"][sc]["recall"]
        for n in (5, 10, 15, 20, 30):
            assert block["recall"][str(n)] == pytest.approx(retr[str(n)])
    assert cli([*argv, "--out", str(out), "--rerank-k", "zero"]) == 2


def test_wrong_checkpoint_role(tiny_dataset, tiny_checkpoint, baselines, tmp_path):
    with pytest.raises(ModelError, match="baseline must map rgb -> rgb"):
        main(tiny_dataset, {"rgb": tiny_checkpoint}, tmp_path / "x", device="cpu")
    with pytest.raises(ModelError, match="cross-modal"):
        main(tiny_dataset, {"cross_modal": baselines["rgb"]}, tmp_path / "y", device="cpu")
    with pytest.raises(ModelError, match="no such checkpoint"):
        resolve_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(EvprError, match="batch_size"):
        main(tiny_dataset, {"cross_modal": tiny_checkpoint}, tmp_path / "z", batch_size=0)


def test_sequence_and_window_rows(tiny_dataset, tiny_checkpoint, tmp_path, capsys):
    """--sequence 1,3 and --windows 10,25: one row each; sequence 1 with one window is the
    retrieval order; the tables have the section; bad values are CLI errors."""
    from evpr.cli import main as cli

    argv = ["evaluate", "--dataset", str(tiny_dataset), "--cross-modal", str(tiny_checkpoint)]
    argv += ["--rerank-k", "5", "--device", "cpu", "--sequence-costs", "distance"]
    out = tmp_path / "seq"
    assert cli([*argv, "--out", str(out), "--sequence", "1,3"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["sequence"]["method"] == "seqslam" and res["sequence"]["lengths"] == [1, 3]
    assert {"sequence_1", "sequence_3"} <= set(res["methods"])
    assert res["methods"]["sequence_3"]["label"] == "Ours (retrieval, sequence 3, seqslam)"
    m = res["methods"]
    for sc, block in m["sequence_1"]["scenarios"].items():
        for n, r in block["recall"].items():  # one query: the retrieval order itself
            assert r == pytest.approx(m["retrieval"]["scenarios"][sc]["recall"][n])
        assert m["sequence_3"]["scenarios"][sc]["n_queries"] == block["n_queries"]
    assert "### Sequence matching" in (out / "tables.md").read_text()
    assert "Ours (retrieval, sequence 3, seqslam)" in capsys.readouterr().out
    # the map scale's sequence rows: the same lengths against the whole route
    route = res["map_scale"]["methods"]
    assert {"retrieval", "sequence_1", "sequence_3"} <= set(route)
    for sc, block in route["sequence_1"]["scenarios"].items():
        for n, r in block["recall"].items():
            assert r == pytest.approx(route["retrieval"]["scenarios"][sc]["recall"][n])

    out = tmp_path / "win"
    windows = ["--windows", "10,25", "--sequence", "2", "--no-map-scale"]
    assert cli([*argv, "--out", str(out), *windows]) == 0
    res = json.loads((out / "results.json").read_text())
    assert "windows" in res["methods"] and "sequence_2_w10-25" in res["methods"]
    assert res["sequence"]["windows_ms"] == [10.0, 25.0]
    for bad in (["--sequence", "0"], ["--sequence", "a"], ["--windows", "-5"]):
        with pytest.raises(SystemExit):
            cli([*argv, "--out", str(tmp_path / "bad"), *bad])
    with pytest.raises(EvprError, match="sequence_method"):
        main(tiny_dataset, tiny_checkpoint, tmp_path / "m", sequence=[2], sequence_method="x")
    with pytest.raises(EvprError, match="sequence_costs"):
        main(tiny_dataset, tiny_checkpoint, tmp_path / "c", sequence=[2], sequence_costs="x")


def _with_fusion(ckpt: Path, out: Path, weight: float, helps: bool, edge: float = 0.0) -> Path:
    """A copy of ``ckpt`` whose re-ranker stage chose depth 5, the fused ``weight`` and the
    edge check's weight ``edge``."""
    d = torch.load(ckpt, map_location="cpu", weights_only=False)
    d["metrics"] = {
        **(d.get("metrics") or {}),
        "best_rerank_k": 5,
        "rerank_distance_weight": weight,
        "rerank_edge_weight": edge,
        "rerank_helps": helps,
    }
    torch.save(d, out)
    return out


@pytest.mark.parametrize("edge", [0.0, 0.5])
def test_sequence_rows_on_fused_costs(tiny_dataset, tiny_checkpoint, tmp_path, edge):
    """--sequence-costs fused: the rows match on ``distance + edge * edge cost - logit / w``
    over the whole shortlist (sequence 1 is that order itself); auto follows the checkpoint's
    val choice; fused without a weight is an error."""
    from evpr.events.edges import shortlist_edge_costs
    from evpr.learning.evaluation import methods as M
    from evpr.learning.evaluation import sequences as S
    from evpr.learning.evaluation.runner import Runner
    from evpr.learning.evaluation.splits import Split, score
    from evpr.learning.model import load_checkpoint

    ck = _with_fusion(tiny_checkpoint, tmp_path / "fused.pt", 2.0, helps=True, edge=edge)
    kw = dict(rerank_k=5, device="cpu", sequence=[1, 3], map_scale=False)
    res = json.loads((main(tiny_dataset, ck, tmp_path / "f", **kw) / "results.json").read_text())
    assert res["sequence"]["costs"] == "fused" and res["sequence"]["distance_weight"] == 2.0
    assert res["sequence"]["edge_weight"] == edge
    assert {"sequence_1_fused", "sequence_3_fused"} <= set(res["methods"])
    assert res["methods"]["sequence_3_fused"]["label"] == "Ours (fused, sequence 3, seqslam)"
    # in-process: the top 30 by retrieval, ordered by the fused cost
    ds, dev = Dataset.open(tiny_dataset), torch.device("cpu")
    model, ckpt = load_checkpoint(ck, dev)
    model.eval()
    sp = Split(ds, "test")
    runner = Runner(ds, dev, 32)
    db, qs = runner.embed(model, ckpt, sp, "t")
    spec = ckpt["preprocess"]
    db_edges = M.edge_maps(runner.loader, sp.db, "rgb", spec)
    ranked, moved = {}, 0
    for t, q in qs.items():
        short = M.retrieve(q.retr, db.retr, S.SEQUENCE_DEPTH)
        logits = M.rerank_scores(model, q.cls, db.cls[short], dev)
        q_edges = M.edge_maps(runner.loader, sp.queries[t], "event", spec)
        d = M.squared_distances(q, db, short) + edge * shortlist_edge_costs(
            q_edges, db_edges, short
        )
        cost = S.sequence_costs(d, logits, 2.0)
        ranked[t] = np.take_along_axis(short, np.argsort(cost, axis=1, kind="stable"), 1)
        moved += int((ranked[t][:, 0] != short[:, 0]).sum())
    assert moved, "the logits never moved a top candidate: fused and distance rows look alike"
    want = score(sp, ranked)["scenarios"]
    for sc, block in res["methods"]["sequence_1_fused"]["scenarios"].items():
        assert block["recall"]["1"] == pytest.approx(want[sc]["recall"]["1"])
    # auto: the service's default; a checkpoint whose val said no re-ranking: distances
    ck0 = _with_fusion(tiny_checkpoint, tmp_path / "off.pt", 2.0, helps=False)
    res0 = json.loads((main(tiny_dataset, ck0, tmp_path / "o", **kw) / "results.json").read_text())
    assert res0["sequence"]["costs"] == "distance" and "sequence_3" in res0["methods"]
    ckw = _with_fusion(tiny_checkpoint, tmp_path / "w0.pt", 0.0, helps=True)
    with pytest.raises(EvprError, match="fused weight"):
        main(tiny_dataset, ckw, tmp_path / "w", sequence_costs="fused", **kw)


def test_sequence_costs_fuse_logits_in_distance_units():
    from evpr.learning.evaluation.sequences import sequence_costs

    d = np.array([[0.5, 0.7, 0.9]])
    assert (sequence_costs(d) == d).all()
    got = sequence_costs(d, np.array([[0.0, 4.0, -2.0]]), 8.0)
    assert got == pytest.approx(np.array([[0.5, 0.2, 1.15]]))
    with pytest.raises(ValueError, match="distance weight"):
        sequence_costs(d, np.zeros((1, 3)), 0.0)


def test_the_confidence_block(evaluated):
    """The checkpoint's calibrators judged on test: per method and scenario, the precision
    metrics, the off-map queries' fixes, and kidnap recovery for the sequences."""
    res = json.loads((evaluated / "results.json").read_text())
    conf = res["confidence"]
    assert set(conf["methods"]) >= {"retrieval", "served", "sequence_5", "sequence_10"}
    for key, m in conf["methods"].items():
        assert 0.5 <= m["threshold"] <= 1.0
        every = m["scenarios"]["all"]
        for name in ("pr_auc", "recall_at_p99", "recall_at_p100", "ece", "brier"):
            assert 0.0 <= every[name] <= 1.0, (key, name)
        assert 0.0 <= every["ece_with_off_map"] <= 1.0, key
        assert every["pr_auc"] <= every["right"] / every["queries"] + 1e-9
        assert every["off_map"]["queries"] > 0 and "pr_curve" in every
        assert set(m["scenarios"]) - {"all"} <= set(res["protocol"]["scenarios"])
    kid = conf["methods"]["sequence_5"]["kidnap"]
    assert kid["sessions"] > 0 and kid["queries_to_fix_median"] >= 1
    assert "### Confidence: p_correct and fixes" in (evaluated / "tables.md").read_text()


def test_map_scale_block_holds_the_whole_route_and_the_same_queries(evaluated, tiny_dataset):
    """The map-scale protocol: the database is every daytime sample (all splits), the queries
    are the paper's (the test split of every traverse), the rows are the cross-modal ones."""
    res = json.loads((evaluated / "results.json").read_text())
    block = res["map_scale"]
    ds = Dataset.open(tiny_dataset)
    route = ds.samples("daytime")
    assert block["protocol"]["database"] == "route"
    assert block["protocol"]["database_size"] == len(route) > res["protocol"]["database_size"]
    assert block["protocol"]["database_splits"] == sorted({s.split for s in route})
    assert len(block["protocol"]["database_splits"]) == 3  # train, val and test images
    assert block["protocol"]["traverses"] == res["protocol"]["traverses"]
    assert set(block["methods"]) == set(res["methods"]) - {"rgb", "aps", "events"}
    for t, r in block["methods"]["retrieval"]["traverses"].items():
        paper = res["methods"]["retrieval"]["traverses"][t]
        n = len(ds.samples(t, "test"))
        # the same queries: every one answerable against the stretch stays answerable
        assert paper["n_queries"] + paper["n_unanswerable"] == n
        assert r["n_queries"] + r["n_unanswerable"] == n
        assert r["n_queries"] >= paper["n_queries"]
    # chance follows the database: the route's images dilute each query's positives
    for sc, ch in block["chance"]["scenarios"].items():
        assert 0 < ch["1"] < res["chance"]["scenarios"][sc]["1"]
    md = (evaluated / "tables.md").read_text()
    assert "Map scale: the whole route as the database" in md
    assert f"route ({len(route)})" in md
