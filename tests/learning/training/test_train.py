"""The training stage end to end on the tiny synthetic route (CPU, seconds)."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from evpr.cli import build_parser
from evpr.core.errors import EvprError
from evpr.datasets.format import Dataset
from evpr.learning.model import load_checkpoint
from evpr.learning.training.cli import _parse_set
from evpr.learning.training.train import main as train_main

RUN_FILES = ("best.pt", "last.pt", "metrics.jsonl", "train.log", "config.json", "args.json")


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _retrieval_run(dataset, tmp_path, **kw):
    """A tiny retrieval-stage run in ``tmp_path/run`` (``kw``: limits and options)."""
    run = tmp_path / "run"
    train_main(dataset=dataset, out=run, preset="tiny", device="cpu", stage="retrieval", **kw)
    return run


def test_run_directory(tiny_checkpoint, tiny_dataset):
    run = tiny_checkpoint.parent
    assert tiny_checkpoint.name == "best.pt"
    for name in (*RUN_FILES, "done.json"):
        assert (run / name).is_file(), name
    import inspect

    recorded = json.loads((run / "args.json").read_text())["args"]
    assert set(recorded) <= set(inspect.signature(train_main).parameters)  # nothing stray
    model, meta = load_checkpoint(tiny_checkpoint, "cpu")
    assert meta["config"]["name"] == "tiny" and meta["modality"] == {
        "query": "event",
        "database": "rgb",
    }
    w, h = Dataset.open(tiny_dataset).sensor
    ev = meta["preprocess"]["event"]
    assert (ev["width"], ev["height"]) == (64, 48)
    assert (ev["frame_width"], ev["frame_height"]) == (w, h) and ev["frame"]["window_us"] == 25_000
    m = _metrics(run)
    assert m[0]["tag"] == "init" and m[-1]["step"] == 30
    # the retrieval stage's best (retrieval.pt; best.pt is the network after the re-ranker
    # stage, tests/learning/training/test_rerank.py) is the best val among the checkpoints of the
    # second half of the run (select_from)
    _, meta = load_checkpoint(run / "retrieval.pt", "cpu")
    late = [x for x in m if x["eligible"]]
    assert late and all(x["eligible"] == (x["step"] >= 15) for x in m if x["tag"] != "init")
    assert meta["metrics"]["score"] == max(x["score"] for x in late)
    by_k = meta["metrics"]["hybrid_r1_by_k"]  # hybrid val R@1 per re-ranking depth
    assert set(by_k) >= {"5", "10"} and all(0.0 <= v <= 1.0 for v in by_k.values())
    best_k = meta["metrics"]["best_rerank_k"]
    assert by_k[str(best_k)] == max(by_k.values())
    gain = meta["metrics"]["rerank_gain"]  # re-ranking at that depth against retrieval alone
    assert gain == pytest.approx(by_k[str(best_k)] - meta["metrics"]["mean_r1"])
    assert meta["metrics"]["rerank_helps"] is (gain > 0)
    assert by_k["10"] == pytest.approx(meta["metrics"]["mean_hybrid_r1"])  # rerank_k = 10
    for x in m:
        assert set(x["retrieval"]) == set(Dataset.open(tiny_dataset).traverses)
        assert 0.0 <= x["mean_r1"] <= 1.0 and 0.0 <= x["mean_hybrid_r1"] <= 1.0
    # the final network: its re-ranker chosen on val by the gain of the best depth and weight
    _, final = load_checkpoint(tiny_checkpoint, "cpu")
    fm = final["metrics"]
    fu = fm["fusion"]
    assert (fu["depth"], fu["distance_weight"]) == (
        fm["best_rerank_k"],
        fm["rerank_distance_weight"],
    )
    assert fm["rerank_gain"] == pytest.approx(fu["r1"] - fm["mean_r1"])
    assert fu["edge_weight"] == fm["rerank_edge_weight"]
    tables = [fu["table"], *(fu.get("edge_table") or {}).values()]  # without and with edges
    assert fu["r1"] == max(v for t in tables for row in t.values() for v in row.values())
    assert fm["rerank_helps"] is (fm["rerank_gain"] > 0)
    assert fm["mean_r1"] == pytest.approx(meta["metrics"]["mean_r1"])  # retrieval is frozen
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["model"]["name"] == "tiny" and cfg["train"]["margin"] == 0.1
    assert "training tiny" in (run / "train.log").read_text()
    x = torch.zeros(1, 1, 48, 64)
    r, c = model.event_branch(x)
    assert r.shape == (1, model.config.retrieval_dim) and c.shape == (1, model.config.cls_dim)


def test_train_request_mirrors_main():
    """What args.json records (evpr.learning.training.options.TrainRequest) is main's arguments, in its
    order, with ``overrides`` for its ``**overrides``."""
    import dataclasses
    import inspect

    from evpr.learning.training.options import TrainRequest

    fields = [f.name for f in dataclasses.fields(TrainRequest)]
    assert fields == list(inspect.signature(train_main).parameters)


def test_finished_run_is_skipped(tiny_checkpoint, tiny_dataset):
    before = tiny_checkpoint.stat().st_mtime_ns
    again = train_main(
        dataset=tiny_dataset, out=tiny_checkpoint.parent, preset="tiny", device="cpu"
    )
    assert again == tiny_checkpoint and tiny_checkpoint.stat().st_mtime_ns == before


def test_statistics_are_recalibrated_once_per_step(tiny_dataset, tmp_path, monkeypatch):
    """Precise BN runs before each validation and mining refresh, but not twice at one step:
    the start of a run validates and then refreshes the mining cache, both at step 0."""
    from evpr.learning.model.network import Branch

    calls: list[int] = []
    real = Branch.recalibrate
    monkeypatch.setattr(Branch, "recalibrate", lambda self, xs: calls.append(1) or real(self, xs))
    train_main(dataset=tiny_dataset, out=tmp_path / "run", preset="tiny", max_steps=2, device="cpu")
    # two branches; validated at step 0 (then refreshed at step 0: skipped) and at step 2
    assert len(calls) == 4


@pytest.mark.parametrize(
    "native, amp, expected", [(True, "auto", True), (False, "auto", False), (True, False, False)]
)
def test_bf16_autocast_on_cpu(tiny_dataset, tmp_path, monkeypatch, native, amp, expected):
    """``amp="auto"`` trains the branches under bf16 autocast on a CPU with native bf16 (here
    pretended, so the path runs on any CPU); the checkpoint stays float32 and says what ran."""
    import evpr.learning.model.device as D
    from evpr.learning.model.network import Branch

    monkeypatch.setattr(D, "cpu_has_native_bf16", lambda: native)
    seen: list[bool] = []
    real = Branch.forward
    monkeypatch.setattr(
        Branch,
        "forward",
        lambda self, x: seen.append(torch.is_autocast_enabled("cpu")) or real(self, x),
    )
    run = tmp_path / "run"
    train_main(dataset=tiny_dataset, out=run, preset="tiny", max_steps=3, device="cpu", amp=amp)
    assert seen and any(seen) is expected
    model, _ = load_checkpoint(run / "last.pt")
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert json.loads((run / "config.json").read_text())["train"]["amp"] == amp
    losses = [m.get("train_loss") for m in _metrics(run)]
    assert all(x is None or x == x for x in losses)  # no NaN


def test_resume(tiny_checkpoint, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint.parent, run)
    (run / "done.json").unlink()
    with pytest.raises(EvprError, match="--resume"):
        train_main(dataset=tiny_dataset, out=run, preset="tiny", max_steps=33, device="cpu")
    train_main(
        dataset=tiny_dataset, out=run, preset="tiny", max_steps=33, device="cpu", resume=True
    )
    m = _metrics(run)
    assert m[-1]["step"] == 33 and m[-2]["step"] == 30
    last = torch.load(run / "last.pt", weights_only=False)
    assert last["train"]["step"] == 33


def test_resume_with_another_optimizer_layout_is_a_clear_error(
    tiny_checkpoint, tiny_dataset, tmp_path
):
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint.parent, run)
    (run / "done.json").unlink()
    with pytest.raises(EvprError, match="reranker_lr_mult"):
        train_main(
            dataset=tiny_dataset,
            out=run,
            preset="tiny",
            max_steps=33,
            device="cpu",
            resume=True,
            reranker_lr_mult=10.0,
        )


def test_bad_arguments(tiny_dataset, tmp_path):
    with pytest.raises(EvprError, match="nonsense"):
        train_main(dataset=tiny_dataset, out=tmp_path / "a", preset="tiny", nonsense=1)
    with pytest.raises(EvprError, match="positives"):
        train_main(dataset=tiny_dataset, out=tmp_path / "b", preset="tiny", positives="x")
    with pytest.raises(EvprError, match="no such dataset"):
        train_main(dataset=tmp_path / "missing", out=tmp_path / "c", preset="tiny")
    for kw, words in (
        ({"max_steps": 1.5}, "max_steps"),
        ({"max_steps": -3}, "max_steps"),
        ({"max_minutes": -1.0}, "max_minutes"),
        ({"max_minutes": 0}, "max_minutes"),
        ({"threads": 0}, "threads"),
        ({"cls_weight": -1.0}, "cls_weight"),
        ({"cls_weight": 0.0, "select": "hybrid"}, "classifier untrained"),
        ({"retrieval_loss": "arcface"}, "retrieval_loss"),
        ({"temperature": 0.0}, "temperature"),
    ):
        with pytest.raises(EvprError, match=words):
            train_main(dataset=tiny_dataset, out=tmp_path / "d", preset="tiny", **kw)
    assert not (tmp_path / "d").exists()  # refused before anything is written


@pytest.mark.parametrize(
    "key, words",
    [
        ("lr", "use --lr instead"),
        ("batch_size", "use --batch-size instead"),
        ("seed", "use --seed instead"),
        ("argv", "not a config field"),  # a parameter of main(), not an option
    ],
)
def test_cli_set_of_an_option_of_its_own_is_refused(key, words, tmp_path, capsys):
    from evpr.cli import main

    argv = ["train", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--set", f"{key}=1"]
    assert main(argv) != 0
    assert words in capsys.readouterr().err


def test_cli_parses():
    args = build_parser().parse_args(
        [
            "train",
            "--dataset",
            "d",
            "--out",
            "o",
            "--preset",
            "tiny",
            "--positives",
            "same",
            "--query-modality",
            "rgb",
            "--set",
            "n_neg=3",
            "--set",
            "lr=0.01",
            "--max-steps",
            "5",
        ]
    )
    assert args.preset == "tiny" and args.positives == "same" and args.max_steps == 5
    assert _parse_set(args.set) == {"n_neg": 3, "lr": 0.01}
    with pytest.raises(EvprError):
        _parse_set(["novalue"])


@pytest.mark.parametrize("retrieval_loss", ["triplet", "infonce"])
def test_training_improves_recall(tiny_dataset, tmp_path, retrieval_loss):
    """Training must beat the untrained network (NetVLAD-initialised, step 0) at matching event
    frames to the RGB images of the places it trains on, with either retrieval loss. The tiny
    route's val stretch (7 places, chance Recall@1 ~0.75) cannot rank networks, so the train
    split is evaluated: this tests that the losses, mining and optimiser learn, not that 23
    places generalise."""
    train_main(
        dataset=tiny_dataset,
        out=tmp_path / "run",
        preset="tiny",
        max_steps=40,
        device="cpu",
        val_split="train",
        val_every=1000,
        min_crop=1.0,
        retrieval_loss=retrieval_loss,
    )
    assert (
        json.loads((tmp_path / "run" / "config.json").read_text())["train"]["retrieval_loss"]
        == retrieval_loss
    )
    m = _metrics(tmp_path / "run")
    assert m[0]["tag"] == "init" and m[-1]["step"] == 40
    init, final = m[0]["mean_r1"], m[-1]["mean_r1"]
    assert final >= init + 0.15, (init, final)
    assert final > m[0]["chance"] + 0.15


@pytest.mark.parametrize(("query", "database"), [("rgb", "rgb"), ("event", "event")])
def test_single_modality_baselines_train(tiny_dataset, tmp_path, query, database):
    """The Table II baselines train with the same code (a few steps)."""
    best = train_main(
        dataset=tiny_dataset,
        out=tmp_path / "run",
        preset="tiny",
        max_steps=2,
        device="cpu",
        query_modality=query,
        database_modality=database,
    )
    model, meta = load_checkpoint(best)
    assert meta["modality"] == {"query": query, "database": database}
    want = {"rgb": 3, "event": 1}
    assert model.event_branch.in_channels == want[query]
    assert model.image_branch is model.event_branch  # one network, as in NetVLAD
    assert meta["config"]["share_branches"] is True


def test_cosine_schedule():
    from evpr.learning.training.config import TrainConfig
    from evpr.learning.training.loop import scheduled_lr

    cfg = TrainConfig(lr=1e-3, warmup_steps=10, final_lr=0.1)
    assert scheduled_lr(cfg, 0, 0.0) == pytest.approx(1e-4)  # warm-up
    assert scheduled_lr(cfg, 50, 0.0) == pytest.approx(1e-3)
    assert scheduled_lr(cfg, 50, 0.5) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    assert scheduled_lr(cfg, 50, 1.0) == pytest.approx(1e-4)
    const = TrainConfig(lr=1e-3, warmup_steps=0, schedule="constant")
    assert scheduled_lr(const, 50, 0.9) == pytest.approx(1e-3)


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_reranker_lr_mult_gives_the_reranker_its_own_group(optimizer):
    from evpr.learning.model.config import get_preset
    from evpr.learning.model.network import CrossModalNet
    from evpr.learning.training.config import TrainConfig
    from evpr.learning.training.loop import make_optimizer

    net = CrossModalNet(get_preset("tiny"))
    one = make_optimizer(net, TrainConfig(optimizer=optimizer))
    assert len(one.param_groups) == 1  # the paper's single rate
    opt = make_optimizer(net, TrainConfig(optimizer=optimizer, reranker_lr_mult=10.0))
    rest, head = opt.param_groups
    assert (rest["lr_mult"], head["lr_mult"]) == (1.0, 10.0)
    assert {id(p) for p in head["params"]} == {id(p) for p in net.reranker.parameters()}
    n_all = sum(1 for p in net.parameters() if p.requires_grad)
    assert len(rest["params"]) + len(head["params"]) == n_all


@pytest.mark.parametrize("cls_weight", [1.0, 0.0])
def test_cls_weight_zero_trains_the_descriptor_alone(tiny_dataset, tmp_path, cls_weight):
    """``cls_weight=0``: the classification heads and the re-ranker are neither run nor
    trained in the retrieval stage (the re-ranker stage trains them on the frozen retriever),
    and the loss is the triplet loss alone; otherwise every parameter is trained."""
    from evpr.learning.model.checkpoint import read_checkpoint

    run = _retrieval_run(tiny_dataset, tmp_path, max_steps=3, cls_weight=cls_weight)
    model, _ = load_checkpoint(run / "last.pt")
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    trained = read_checkpoint(run / "last.pt")["train"]["optimizer"]["state"]
    cls_names = {n for n in names if ".classification." in n or n.startswith("reranker.")}
    assert cls_names and len(cls_names) < len(names)
    # Adam keeps state for exactly the parameters that received gradients
    expected = len(names) - (len(cls_names) if cls_weight == 0 else 0)
    assert len(trained) == expected
    vals = _metrics(run)
    losses = [m["train_loss"] for m in vals if m["train_loss"] is not None]
    assert losses and all(x == x for x in losses)  # the total loss is never NaN
    # an untrained classifier never makes an export re-rank by default
    assert all(m["classifier_trained"] is (cls_weight > 0) for m in vals)
    if cls_weight == 0:
        assert not any(m["rerank_helps"] for m in vals)


def test_select_last_keeps_the_last_validation(tiny_dataset, tmp_path):
    """``select="last"``: ``best.pt`` is the checkpoint of the run's last validation, whatever
    the val scores of the earlier ones."""
    from evpr.learning.model.checkpoint import read_checkpoint

    run = _retrieval_run(tiny_dataset, tmp_path, max_steps=4, select="last", val_every=1)
    vals = _metrics(run)
    assert [m["step"] for m in vals] == [0, 1, 2, 3, 4, 4]  # init, every step, the epoch end
    best = read_checkpoint(run / "best.pt")
    assert best["metrics"]["step"] == 4 and best["metrics"]["tag"] == vals[-1]["tag"]
    with pytest.raises(EvprError, match="'last'"):
        train_main(dataset=tiny_dataset, out=tmp_path / "x", preset="tiny", select="first")


def test_presets_retrieval_losses():
    """``paper`` trains with the paper's triplet loss; ``lite`` with InfoNCE (its measured
    default, docs/training.md); ``--set retrieval_loss=triplet`` brings the paper's back."""
    from evpr.learning.training.config import train_config

    assert train_config("paper").retrieval_loss == "triplet"
    lite = train_config("lite")
    assert (lite.retrieval_loss, lite.temperature) == ("infonce", 0.1)
    assert train_config("lite", retrieval_loss="triplet").retrieval_loss == "triplet"
