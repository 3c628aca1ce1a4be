"""The re-ranker stage: feature cache, shortlist mining, a tiny run, resume, the val choice."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from evpr.core.errors import EvprError
from evpr.core.scoring import EDGE_WEIGHTS
from evpr.datasets.format import Dataset
from evpr.events.edges import EdgeConfig
from evpr.learning.model import load_checkpoint
from evpr.learning.training.rerank.shortlists import mine_shortlists, near_far_auc
from evpr.learning.training.train import main as train_main


def _metrics(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _stage(tiny_checkpoint, tiny_dataset, out, **options):
    """The re-ranker stage alone on the tiny checkpoint's retrieval network, into ``out``."""
    return train_main(
        dataset=tiny_dataset,
        out=out,
        stage="rerank",
        from_checkpoint=tiny_checkpoint.parent / "retrieval.pt",
        device="cpu",
        **options,
    )


#: A run that learns the tiny route's train shortlists, scored on them (its val stretch of 5
#: places cannot measure generalisation), with the paper's BCE on the logit.
LEARNING_RUN = dict(
    rerank_epochs=25, rerank_val_split="train", rerank_lr=3e-3, rerank_residual_weight=0.0
)


# --- feature cache -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "spill, cls_input", [(False, "backbone"), (True, "backbone"), (False, "retrieval")]
)
def test_feature_cache(tiny_checkpoint, tiny_dataset, tmp_path, spill, cls_input):
    """View 0 is the classification head's input of the serving view (the backbone maps, or
    the retrieval head's local features), the others random crops; the descriptors are the
    branch's; a cache over the memory limit is a memory-mapped file, deleted on close."""
    from evpr.events.frame import FrameConfig
    from evpr.learning.model.config import ModelConfig
    from evpr.learning.training.data import InputStore
    from evpr.learning.training.rerank.features import build_feature_cache
    from evpr.learning.training.rerank.stage import _load_model

    model, meta = load_checkpoint(tiny_checkpoint, "cpu")
    if cls_input != "backbone":
        cfg = ModelConfig.from_dict({**meta["config"], "cls_input": cls_input})
        model = _load_model(cfg, model.state_dict(), new_heads=True).eval()
    ds = Dataset.open(tiny_dataset)
    spec = meta["preprocess"]
    store = InputStore(ds, spec, FrameConfig.from_dict(spec["event"]["frame"]))
    samples = store.load(ds.samples("daytime", "train"), "rgb")
    cache = build_feature_cache(
        model.image_branch,
        store,
        samples,
        "rgb",
        torch.device("cpu"),
        views=3,
        rng=np.random.default_rng(0),
        batch_size=4,
        max_memory_bytes=1 if spill else 2 << 30,
        spill_dir=tmp_path,
        desc="db",
    )
    x = torch.from_numpy(store.batch(samples, "rgb"))
    with torch.no_grad():
        f = model.image_branch.backbone(x)
        if cls_input == "retrieval":
            f = model.image_branch.retrieval.local_features(f)
        r, _ = model.image_branch(x)
    assert cache.feats.shape == (len(samples), 3, *f.shape[1:])
    assert cache.feats.dtype == np.float16
    np.testing.assert_allclose(cache.get(np.arange(len(samples))).numpy(), f.numpy(), atol=2e-2)
    np.testing.assert_allclose(cache.desc, r.numpy(), atol=1e-5)
    crops = cache.get(np.arange(len(samples)), np.full(len(samples), 1)).numpy()
    assert not np.allclose(crops, f.numpy(), atol=2e-2)  # a random crop, not the view
    assert isinstance(cache.feats, np.memmap) == spill
    if spill:
        assert cache.path.is_file() and cache.path.parent == tmp_path
        path = cache.path
        cache.close()
        assert not path.exists()


# --- shortlists --------------------------------------------------------------------------------
def _line(n: int, step_m: float) -> np.ndarray:
    """n positions ``step_m`` apart along a meridian (lat, lon in degrees)."""
    return np.stack([np.arange(n) * step_m / 111_195.0, np.zeros(n)], axis=1)


def test_shortlists_are_labelled_by_gps():
    rng = np.random.default_rng(0)
    db_ll = _line(40, 10.0)
    q_ll = db_ll[::3] + rng.normal(0, 2e-5, (14, 2))
    db = rng.normal(size=(40, 8)).astype(np.float32)
    q = db[::3] + rng.normal(0, 0.8, (14, 8)).astype(np.float32)
    sh = mine_shortlists(q, db, q_ll, db_ll, k=12, radius_m=35.0)
    assert sh.cand.shape == sh.label.shape == sh.sq_dist.shape == (14, 12)
    from evpr.core.geo import pairwise_m

    d = pairwise_m(q_ll, db_ll)
    got = np.take_along_axis(d, sh.cand, axis=1)
    assert (sh.label == (got <= 35.0)).all()  # no positive ever labelled negative
    diff = q[:, None] - db[sh.cand]
    np.testing.assert_allclose(sh.sq_dist, (diff**2).sum(-1), rtol=1e-5)
    # the first candidates are the nearest descriptors (retrieval order), unless forced
    full = ((q[:, None] - db[None]) ** 2).sum(-1)
    for i in np.flatnonzero(~sh.forced):
        assert list(sh.cand[i]) == list(np.argsort(full[i], kind="stable")[:12])
    assert sh.weight.all()  # pos_radius_m = radius: every candidate counts


def test_shortlists_force_a_positive_and_exclude_own_input():
    db_ll = _line(30, 10.0)
    q_ll = db_ll[[2, 20]]
    db = np.eye(30, dtype=np.float32)
    q = np.zeros((2, 30), np.float32)
    q[0, 25:28] = q[1, 0:3] = 1.0  # both descriptors point far from the query's place
    sh = mine_shortlists(q, db, q_ll, db_ll, k=3, radius_m=15.0)
    assert sh.forced.all()
    assert list(sh.cand[:, -1]) == [2, 20] and sh.label[:, -1].all()
    # one modality: a query never meets its own input (row 2 for query 0)
    sh = mine_shortlists(db[[2, 20]], db, q_ll, db_ll, k=5, exclude=np.array([2, -1]))
    assert 2 not in sh.cand[0] and 20 in sh.cand[1]
    assert sh.cand.shape == (2, 5)


def test_shortlists_leave_the_gap_out_of_the_loss():
    db_ll = _line(20, 10.0)
    q_ll = db_ll[[10]]
    db = np.eye(20, dtype=np.float32)
    q = np.full((1, 20), 0.1, np.float32)
    sh = mine_shortlists(q, db, q_ll, db_ll, k=20, radius_m=35.5, pos_radius_m=10.5)
    d = np.abs(sh.cand[0] - 10) * 10.0  # metres, to within a few mm
    assert (sh.label[0] == (d <= 35)).all()
    assert (sh.weight[0] == ((d <= 10) | (d > 35))).all()  # 20-30 m: neither
    assert sh.weight[0].sum() == 20 - 4


def test_near_far_auc():
    y = np.array([1, 1, 0, 0, 0], bool)
    assert near_far_auc(np.array([5, 4, 3, 2, 1.0]), y) == 1.0
    assert near_far_auc(np.array([1, 2, 3, 4, 5.0]), y) == 0.0
    assert near_far_auc(np.ones(5), y) == 0.5  # ties count half
    rng = np.random.default_rng(0)
    s, yy = rng.normal(size=300), rng.random(300) < 0.3
    brute = np.mean([(a > b) + 0.5 * (a == b) for a in s[yy] for b in s[~yy]])
    assert near_far_auc(s, yy) == pytest.approx(brute)
    assert np.isnan(near_far_auc(s, np.ones(300, bool)))


# --- the stage ---------------------------------------------------------------------------------
def test_the_default_run_has_both_stages(tiny_checkpoint):
    """``evpr train`` trains retrieval, then the re-ranker: best.pt is the stage's network,
    retrieval.pt the first stage's, and only the re-ranker's weights differ between them."""
    run = tiny_checkpoint.parent
    assert (run / "retrieval.pt").is_file() and (run / "rerank" / "done.json").is_file()
    _, meta = load_checkpoint(tiny_checkpoint)
    assert meta["metrics"]["stage"] == "rerank"
    a = torch.load(run / "retrieval.pt", weights_only=False)["state_dict"]
    b = torch.load(tiny_checkpoint, weights_only=False)["state_dict"]
    trained = ("classification.", "reranker.mlp.")
    for k in a:
        same = torch.equal(a[k], b[k])
        if not any(t in k for t in trained):
            assert same, k  # frozen: backbones, retrieval heads, Count Sketch
    assert any(not torch.equal(a[k], b[k]) for k in a if "classification." in k)


def test_classifier_learns_on_the_shortlists(tiny_checkpoint, tiny_dataset, tmp_path):
    """The stage's BCE on cached features must teach the classifier to tell the shortlists'
    near candidates from the far ones: its near/far AUC rises clearly above chance. The
    tiny route's val stretch (5 places) cannot measure generalisation, so the train split
    is scored, as the retrieval stage's test does; the demo route's figures are in
    docs/training.md."""
    # the paper's BCE on the logit: the AUC is the logit's
    best = _stage(
        tiny_checkpoint, tiny_dataset, tmp_path / "stage", **LEARNING_RUN, rerank_select="val"
    )
    m = _metrics(tmp_path / "stage" / "metrics.jsonl")
    assert [x["epoch"] for x in m] == list(range(26))
    assert len(m[-1]["fusion"]["table"]) == 10  # every weight: the loss was on the logit
    assert m[-1]["train_auc"] >= 0.75 and m[-1]["train_auc"] > m[0]["train_auc"] + 0.1
    assert m[-1]["val_auc"] >= 0.75
    _, meta = load_checkpoint(best)
    # best.pt: the epoch val chose, by its gain averaged with the two before it
    for i, x in enumerate(m):
        assert x["smoothed_gain"] == pytest.approx(
            np.mean([y["rerank_gain"] for y in m[max(0, i - 2) : i + 1]])
        )
    chosen = max(m, key=lambda x: (x["smoothed_gain"], x["rerank_gain"], x["val_auc"]))
    assert meta["metrics"]["epoch"] == chosen["epoch"]


def test_stage_resumes(tiny_checkpoint, tiny_dataset, tmp_path):
    out = tmp_path / "stage"
    _stage(tiny_checkpoint, tiny_dataset, out, rerank_epochs=2)
    (out / "done.json").unlink()
    with pytest.raises(EvprError, match="--resume"):
        _stage(tiny_checkpoint, tiny_dataset, out, rerank_epochs=4)
    _stage(tiny_checkpoint, tiny_dataset, out, rerank_epochs=4, resume=True)
    m = _metrics(out / "metrics.jsonl")
    assert [x["epoch"] for x in m] == [0, 1, 2, 3, 4]
    assert [x["step"] for x in m] == sorted(x["step"] for x in m) and m[-1]["step"] > m[2]["step"]
    last = torch.load(out / "last.pt", weights_only=False)
    assert last["rerank_stage"]["epoch"] == 4


def test_stage_arguments_are_checked(tiny_checkpoint, tiny_dataset, tmp_path):
    ck = tiny_checkpoint.parent / "retrieval.pt"
    with pytest.raises(EvprError, match="--from"):
        train_main(dataset=tiny_dataset, out=tmp_path / "a", stage="rerank")
    with pytest.raises(EvprError, match="--from"):
        train_main(dataset=tiny_dataset, out=tmp_path / "a", from_checkpoint=ck)
    with pytest.raises(EvprError, match="stage"):
        train_main(dataset=tiny_dataset, out=tmp_path / "a", stage="both")
    with pytest.raises(EvprError, match="epochs"):
        train_main(
            dataset=tiny_dataset, out=tmp_path / "a", stage="rerank", from_checkpoint=ck,
            rerank_epochs=-1,
        )  # fmt: skip
    with pytest.raises(EvprError, match="rerank_nonsense"):
        train_main(dataset=tiny_dataset, out=tmp_path / "a", rerank_nonsense=1)
    assert not (tmp_path / "a").exists()  # refused before anything is written


def test_retrieval_stage_alone(tiny_dataset, tmp_path):
    best = train_main(
        dataset=tiny_dataset, out=tmp_path / "r", preset="tiny", max_steps=2, device="cpu",
        stage="retrieval",
    )  # fmt: skip
    assert best == tmp_path / "r" / "best.pt" and not (tmp_path / "r" / "rerank").exists()
    _, meta = load_checkpoint(best)
    assert meta["metrics"].get("stage") is None  # the retrieval stage's own checkpoint


def test_model_json_follows_val(tiny_checkpoint, tiny_dataset, tmp_path):
    """The export writes the stage's val choice: re-rank by default only when it won on val,
    at its depth, with its fused-score weight."""
    from model_export.export import main as export_main

    _, meta = load_checkpoint(tiny_checkpoint)
    m = meta["metrics"]
    for helps in (True, False):
        ck = torch.load(tiny_checkpoint, weights_only=False)
        ck["metrics"].update(rerank_helps=helps, rerank_gain=0.1 if helps else -0.1)
        ck["metrics"]["rerank_distance_weight"] = 4.0
        ck["metrics"]["rerank_edge_weight"] = 0.32
        ck["metrics"]["edge_check"] = EdgeConfig(cap_px=6.0).to_dict()
        path = tmp_path / f"ck-{helps}.pt"
        torch.save(ck, path)
        out = export_main(checkpoint=path, out=tmp_path / f"models-{helps}")
        mj = json.loads((out / "model.json").read_text())
        assert mj["rerank"] is helps
        assert mj["rerank_depth"] == m["best_rerank_k"]
        assert mj["rerank_distance_weight"] == 4.0
        assert mj["rerank_edge_weight"] == 0.32
        assert EdgeConfig.from_dict(mj["edge_check"]) == EdgeConfig(cap_px=6.0)
    shutil.rmtree(tmp_path / "models-True")


@pytest.mark.slow
def test_paper_preset_stage_runs_one_step(tiny_dataset, tmp_path):
    """The ``paper`` network (VGG16, 4096-d features, CBP to 1024) gets the same stage: one
    step on CPU (its real training wants CUDA: ``--device auto`` takes it when present)."""
    from evpr.core.preprocess import default_spec
    from evpr.events.frame import FrameConfig
    from evpr.learning.model.checkpoint import save_checkpoint
    from evpr.learning.model.config import get_preset
    from evpr.learning.model.network import CrossModalNet

    torch.manual_seed(0)
    net = CrossModalNet(get_preset("paper"))
    w, h = Dataset.open(tiny_dataset).sensor
    spec = default_spec(346, 260, w, h, FrameConfig().to_dict())
    ck = save_checkpoint(tmp_path / "paper.pt", net, preprocess=spec)
    best = train_main(
        dataset=tiny_dataset,
        out=tmp_path / "stage",
        stage="rerank",
        from_checkpoint=ck,
        device="cpu",
        rerank_epochs=1,
        rerank_batch_size=64,  # every train query in one step
        rerank_views=1,
        rerank_batch_embed=8,
    )
    m = _metrics(tmp_path / "stage" / "metrics.jsonl")
    assert [(x["epoch"], x["step"]) for x in m] == [(0, 0), (1, 1)]
    model, meta = load_checkpoint(best)
    assert meta["config"]["name"] == "paper" and meta["metrics"]["stage"] == "rerank"
    assert model.reranker.cbp.in_dim == 4096 and model.reranker.cbp.out_dim == 1024
    # the network after the step (best.pt is whichever epoch, 0 or 1, won on val)
    after = torch.load(tmp_path / "stage" / "last.pt", weights_only=False)["state_dict"]
    before = torch.load(ck, weights_only=False)["state_dict"]
    assert not torch.equal(after["reranker.mlp.0.weight"], before["reranker.mlp.0.weight"])
    assert torch.equal(after["event_branch.backbone.features.0.weight"],
                       before["event_branch.backbone.features.0.weight"])  # fmt: skip


def test_an_interrupted_stage_resumes_after_a_finished_retrieval(tiny_checkpoint, tmp_path):
    """Both stages: when retrieval finished and the re-ranker stage was interrupted, the next
    run (with or without --resume) continues the stage and leaves retrieval alone."""
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint.parent, run)
    dataset = json.loads((run / "args.json").read_text())["args"]["dataset"]
    (run / "rerank" / "done.json").unlink()
    (run / "best.pt").unlink()
    before = (run / "retrieval.pt").stat().st_mtime_ns
    n = len(_metrics(run / "rerank" / "metrics.jsonl"))
    best = train_main(
        dataset=dataset, out=run, preset="tiny", device="cpu", resume=True, rerank_epochs=8
    )  # the stage (6 epochs) goes on to 8
    assert best == run / "best.pt" and best.is_file()
    assert (run / "retrieval.pt").stat().st_mtime_ns == before  # not retrained
    assert len(_metrics(run / "metrics.jsonl")) == len(
        _metrics(tiny_checkpoint.parent / "metrics.jsonl")
    )
    m = _metrics(run / "rerank" / "metrics.jsonl")
    assert [x["epoch"] for x in m] == list(range(n)) + [n, n + 1]
    assert (run / "rerank" / "done.json").is_file()


def test_lite_heads_read_the_retrieval_features():
    """``lite``'s stage builds its heads on the retrieval head's local features; a ``heads``
    option is merged into that, and ``cls_input="backbone"`` undoes it."""
    from evpr.learning.training.rerank.config import rerank_config

    assert rerank_config("lite").heads == {"cls_input": "retrieval"}
    assert rerank_config("lite", heads={"cls_pool": [4, 4]}).heads == {
        "cls_input": "retrieval", "cls_pool": [4, 4]
    }  # fmt: skip
    assert rerank_config("lite", heads={"cls_input": "backbone"}).heads == {"cls_input": "backbone"}
    assert rerank_config("tiny").heads == {} and rerank_config("paper").heads == {}
    with pytest.raises(EvprError, match="heads"):
        rerank_config("lite", heads={"backbone": [8]})


def test_heads_on_retrieval_features_learn_and_export(tiny_checkpoint, tiny_dataset, tmp_path):
    """Fresh heads on the local features, started alike in both branches, learn the train
    shortlists (near/far AUC clearly above chance), and the network exports with the parity
    check passing (the service runs the same function)."""
    from model_export.export import main as export_main

    best = _stage(
        tiny_checkpoint,
        tiny_dataset,
        tmp_path / "stage",
        **LEARNING_RUN,
        rerank_heads={"cls_input": "retrieval"},
    )
    m = _metrics(tmp_path / "stage" / "metrics.jsonl")
    assert m[-1]["train_auc"] >= 0.75 and m[-1]["train_auc"] > m[0]["train_auc"] + 0.1
    model, meta = load_checkpoint(best)
    assert meta["config"]["cls_input"] == "retrieval"
    assert meta["metrics"]["epoch"] == 25  # select="last": the final epoch, val's K and w
    assert model.event_branch.classification.fc.in_features == 16 * 2 * 2  # tiny: 16 ch, 2x2
    before = torch.load(tiny_checkpoint.parent / "retrieval.pt", weights_only=False)["state_dict"]
    after = model.state_dict()
    for k, v in before.items():  # retrieval frozen: same descriptors, same index
        if ".classification." not in k and not k.startswith("reranker."):
            assert torch.equal(after[k], v), k
    out = export_main(checkpoint=best, out=tmp_path / "models", dataset=tiny_dataset)
    mj = json.loads((out / "model.json").read_text())
    assert mj["config"]["cls_input"] == "retrieval"


@pytest.mark.parametrize("factor", [1.0, 4.0])
def test_fused_weights_start_at_a_multiple_of_the_trained_one(
    tiny_checkpoint, tiny_dataset, tmp_path, factor
):
    """With the loss on the fused score, val is offered the classifier's order (0) and the
    grid's weights from ``min_weight_factor`` x the trained one up (with factor 1, the learnt
    weight too), never a smaller one."""
    _stage(
        tiny_checkpoint, tiny_dataset, tmp_path / "stage", rerank_epochs=2,
        rerank_residual_weight=8.0, rerank_min_weight_factor=factor,
    )  # fmt: skip
    for x in _metrics(tmp_path / "stage" / "metrics.jsonl"):
        ws = sorted(float(w) for w in x["fusion"]["table"])
        learnt = x["learnt_distance_weight"]
        assert ws[0] == 0.0
        assert all(w >= factor * min(learnt, 8.0) - 1e-3 for w in ws[1:])
        assert {32.0, 64.0, 128.0} <= set(ws) and 4.0 not in ws
        if factor == 1.0:
            assert round(learnt, 3) in ws and 16.0 in ws
        else:
            assert 16.0 not in ws and round(learnt, 3) not in ws
    with pytest.raises(EvprError, match="min_weight_factor"):
        _stage(tiny_checkpoint, tiny_dataset, tmp_path / "x", rerank_min_weight_factor=0.5)


def test_stage_starts_from_a_carried_reranker(tiny_checkpoint, tiny_dataset, tmp_path):
    """With ``init`` carrying a re-ranker of the same heads, the stage's heads start from it
    (its epoch 0 scores what the carried re-ranker scored), in ``--stage rerank`` and in a
    whole run; without one, or with one of other heads, they start fresh."""
    from evpr.learning.model.init_weights import write_init

    heads = {"rerank_heads": {"cls_input": "retrieval"}}
    _stage(tiny_checkpoint, tiny_dataset, tmp_path / "a", **LEARNING_RUN, **heads)
    trained = _metrics(tmp_path / "a" / "metrics.jsonl")
    assert trained[-1]["train_auc"] > trained[0]["train_auc"] + 0.1
    init = write_init(
        tiny_checkpoint.parent / "retrieval.pt", tmp_path / "init.pt", {},
        reranker=tmp_path / "a" / "best.pt",
    )  # fmt: skip
    run = dict(LEARNING_RUN, rerank_epochs=1, **heads)
    _stage(tiny_checkpoint, tiny_dataset, tmp_path / "b", init=str(init), **run)
    m = _metrics(tmp_path / "b" / "metrics.jsonl")
    assert m[0]["train_auc"] == pytest.approx(trained[-1]["train_auc"], abs=0.02)
    conf = json.loads((tmp_path / "b" / "config.json").read_text())
    assert conf["init"]["path"] == str(init) and conf["init"]["tensors"] > 0
    # other heads than the carried ones: fresh heads, as without init
    _stage(
        tiny_checkpoint,
        tiny_dataset,
        tmp_path / "c",
        init=str(init),
        **dict(run, rerank_heads={"cls_input": "retrieval", "cls_dim": 16}),
    )
    assert json.loads((tmp_path / "c" / "config.json").read_text())["init"] is None
    # a whole run hands its --init to the re-ranker stage
    whole = train_main(
        dataset=tiny_dataset, out=tmp_path / "d", preset="tiny", device="cpu", max_steps=2,
        init=str(init), **run,
    )  # fmt: skip
    assert json.loads((whole.parent / "rerank" / "config.json").read_text())["init"]["tensors"]
    # a re-ranker stage's own checkpoint as --init: its branches (the joint heads, built to
    # another config, stay fresh) and its re-ranker
    whole = train_main(
        dataset=tiny_dataset, out=tmp_path / "e", preset="tiny", device="cpu", max_steps=2,
        init=str(tmp_path / "a" / "best.pt"), **run,
    )  # fmt: skip
    conf = json.loads((whole.parent / "config.json").read_text())["init"]
    assert conf["tensors"] > 0 and conf["classification_heads"] is False
    assert json.loads((whole.parent / "rerank" / "config.json").read_text())["init"]["tensors"]


def test_val_chooses_the_edge_weight_with_the_fused_weight(tiny_checkpoint, tiny_dataset, tmp_path):
    """Every validation scores the edge check's weights with each fused weight > 0; the chosen
    one and the check's parameters go into the metrics (and so model.json);
    ``rerank_edge_weights=[0]`` turns the check off."""
    _stage(tiny_checkpoint, tiny_dataset, tmp_path / "on", rerank_epochs=1)
    m = _metrics(tmp_path / "on" / "metrics.jsonl")[-1]
    assert set(m["fusion"]["edge_table"]) == {str(e) for e in EDGE_WEIGHTS if e}
    assert "0.0" not in m["fusion"]["edge_table"]["0.32"]  # not with the classifier's order
    assert m["rerank_edge_weight"] in EDGE_WEIGHTS
    assert EdgeConfig.from_dict(m["edge_check"]) == EdgeConfig()
    if m["rerank_edge_weight"]:
        assert m["rerank_distance_weight"] > 0
    _stage(
        tiny_checkpoint, tiny_dataset, tmp_path / "off", rerank_epochs=1, rerank_edge_weights=[0]
    )
    off = _metrics(tmp_path / "off" / "metrics.jsonl")[-1]
    assert off["rerank_edge_weight"] == 0.0 and "edge_table" not in off["fusion"]
    with pytest.raises(EvprError, match="edge_weights"):
        _stage(tiny_checkpoint, tiny_dataset, tmp_path / "x", rerank_edge_weights=[-1])
