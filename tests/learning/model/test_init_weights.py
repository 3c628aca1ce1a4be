"""Initial weights (``--init``): slim init files, loading them, and the shipped pretrained ones."""

from __future__ import annotations

import json

import pytest
import torch

from evpr.core.errors import EvprError, ModelError
from evpr.learning.model import load_checkpoint
from evpr.learning.model.config import get_preset
from evpr.learning.model.init_weights import (
    BRANCHES,
    FORMAT,
    PRETRAINED_DIR,
    init_source_of,
    is_reranker_key,
    load_init,
    load_reranker_init,
    pretrained_path,
    resolve_init,
    write_init,
)
from evpr.learning.model.network import CrossModalNet
from evpr.learning.training.train import FINETUNE_LR
from evpr.learning.training.train import main as train_main


def _branches(model):
    return {k: v.clone() for k, v in model.state_dict().items() if k.startswith(BRANCHES)}


def test_write_and_load_an_init_file(tiny_checkpoint, tmp_path):
    src, _ = load_checkpoint(tiny_checkpoint)
    path = write_init(tiny_checkpoint, tmp_path / "init.pt", {"note": "test"})
    d = torch.load(path, weights_only=True)  # tensors, strings and numbers only
    assert d["format"] == FORMAT and d["source"] == {"note": "test"}
    assert all(k.startswith(BRANCHES) for k in d["state_dict"])
    floats = [v for v in d["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert path.stat().st_size < 0.6 * tiny_checkpoint.stat().st_size

    torch.manual_seed(1)
    fresh = CrossModalNet(src.config)
    rr_before = {k: v.clone() for k, v in fresh.state_dict().items() if k.startswith("reranker")}
    info = load_init(fresh, path)
    assert info["tensors"] == len(_branches(src)) and len(info["sha256"]) == 64
    want, got = _branches(src), _branches(fresh)
    for k, v in want.items():
        assert got[k].dtype == v.dtype
        torch.testing.assert_close(got[k], v, atol=2e-3, rtol=2e-3)  # float16 storage
    for k, v in rr_before.items():  # the re-ranker is not carried
        assert torch.equal(fresh.state_dict()[k], v)
    # a full checkpoint is an init too, exactly
    info = load_init(fresh, tiny_checkpoint)
    for k, v in _branches(fresh).items():
        assert torch.equal(v, want[k])


def test_the_provenance_a_continued_file_carries(tiny_checkpoint, tmp_path):
    shipped = init_source_of("pretrained")
    assert shipped["route_seeds"] and len(shipped["sha256"]) == 64
    path = write_init(tiny_checkpoint, tmp_path / "init.pt", {"route_seeds": [7], "steps": 3})
    from evpr.core.hashing import sha256_file

    assert init_source_of(path) == {"route_seeds": [7], "steps": 3, "sha256": sha256_file(path)}
    with pytest.raises(ModelError, match="no provenance"):  # a checkpoint: routes unknown
        init_source_of(tiny_checkpoint)


def test_an_init_of_another_architecture_is_refused_whole(tiny_checkpoint, tmp_path):
    model = CrossModalNet(get_preset("tiny", mlp_hidden=[16, 8]))  # same branches: loads
    load_init(model, tiny_checkpoint)
    other = CrossModalNet(get_preset("tiny", vlad_dim=8))
    before = _branches(other)
    with pytest.raises(ModelError, match="do not fit this network.*another shape"):
        load_init(other, tiny_checkpoint)
    assert all(torch.equal(v, before[k]) for k, v in _branches(other).items())  # untouched
    shared = CrossModalNet(get_preset("tiny", query_modality="rgb", share_branches=True))
    with pytest.raises(ModelError, match="missing|another shape"):
        load_init(shared, tiny_checkpoint)


def test_bad_init_files(tmp_path):
    model = CrossModalNet(get_preset("tiny"))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ModelError, match="cannot read init weights"):
        load_init(model, junk)
    torch.save({"format": "something/9", "state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="not an evpr checkpoint or init file"):
        load_init(model, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="no such file"):
        resolve_init(tmp_path / "missing.pt", "tiny")
    with pytest.raises(ModelError, match="no pretrained weights for preset 'paper'"):
        resolve_init("pretrained", "paper")


def test_the_shipped_lite_weights_fit_the_lite_preset():
    """The file under evpr/pretrained/ must load into today's lite network: a change of the
    preset's architecture has to rebuild it (scripts/pretrain_lite.sh)."""
    path = pretrained_path("lite")
    assert path.parent == PRETRAINED_DIR and path.stat().st_size < 4 * 2**20  # a few MB at most
    model = CrossModalNet(get_preset("lite"))
    info = load_init(model, path)
    assert info["tensors"] > 0
    src = info["source"]
    assert {"route_seeds", "places", "steps", "commit"} <= set(src)
    assert not {0, 1, 2} & set(src["route_seeds"])  # never the routes we evaluate on
    # and the re-ranker its stage trained, built to the heads lite's stage builds
    from evpr.learning.training.rerank.config import rerank_config

    heads = get_preset("lite", **rerank_config("lite").heads)
    assert load_reranker_init(CrossModalNet(heads), path)["tensors"] > 0
    assert load_reranker_init(model, path) is None  # the joint heads: another input
    assert src["reranker"]["epochs"] > 0


def _reranker(model):
    return {k: v.clone() for k, v in model.state_dict().items() if is_reranker_key(k)}


def test_an_init_file_carries_the_reranker_trained_on_its_branches(tiny_checkpoint, tmp_path):
    """``write_init(..., reranker=)`` adds a re-ranker stage's heads and MLP; they load into a
    network of the same heads only, and only from a stage run on the same branches."""
    run = tiny_checkpoint.parent  # retrieval.pt and the re-ranker stage's best.pt
    path = write_init(run / "retrieval.pt", tmp_path / "init.pt", {}, reranker=tiny_checkpoint)
    d = torch.load(path, weights_only=True)
    assert d["reranker"]["heads"]["cls_pool"] == d["config"]["cls_pool"]
    assert all(is_reranker_key(k) for k in d["reranker"]["state_dict"])
    stage, _ = load_checkpoint(tiny_checkpoint)
    torch.manual_seed(3)
    fresh = CrossModalNet(stage.config)
    branches = {k: v for k, v in _branches(fresh).items() if not is_reranker_key(k)}
    info = load_reranker_init(fresh, path)
    assert info["tensors"] == len(_reranker(stage)) and len(info["sha256"]) == 64
    for k, v in _reranker(stage).items():
        torch.testing.assert_close(fresh.state_dict()[k], v, atol=2e-3, rtol=2e-3)
    for k, v in branches.items():  # the branches are load_init's business, not this one's
        assert torch.equal(fresh.state_dict()[k], v)
    other = CrossModalNet(get_preset("tiny", mlp_hidden=[12, 6]))
    before = _reranker(other)
    assert load_reranker_init(other, path) is None  # other heads: they start afresh
    assert all(torch.equal(v, before[k]) for k, v in _reranker(other).items())
    assert load_reranker_init(fresh, write_init(tiny_checkpoint, tmp_path / "b.pt", {})) is None
    # a re-ranker trained on other branches is refused
    moved = torch.load(run / "retrieval.pt", weights_only=False)
    key = next(k for k in moved["state_dict"] if "backbone" in k)
    moved["state_dict"][key] = moved["state_dict"][key] + 1.0
    torch.save(moved, tmp_path / "moved.pt")
    with pytest.raises(ModelError, match="not a re-ranker trained on"):
        write_init(tmp_path / "moved.pt", tmp_path / "c.pt", {}, reranker=tiny_checkpoint)
    assert not (tmp_path / "c.pt").exists()


def test_training_from_an_init(tiny_checkpoint, tiny_dataset, tmp_path):
    init = write_init(tiny_checkpoint, tmp_path / "init.pt", {"note": "test"})
    run = tmp_path / "run"
    train_main(
        dataset=tiny_dataset,
        out=run,
        preset="tiny",
        device="cpu",
        stage="retrieval",
        max_steps=2,
        init=str(init),
    )
    conf = json.loads((run / "config.json").read_text())
    assert conf["init"]["path"] == str(init) and conf["init"]["source"] == {"note": "test"}
    assert conf["train"]["lr"] == FINETUNE_LR  # a fine-tune's rate unless --lr says otherwise
    assert json.loads((run / "args.json").read_text())["args"]["init"] == str(init)
    log = (run / "train.log").read_text()
    assert "initial weights" in log and "NetVLAD initialised" not in log  # no k-means
    train_main(
        dataset=tiny_dataset,
        out=tmp_path / "run2",
        preset="tiny",
        device="cpu",
        stage="retrieval",
        max_steps=1,
        init=str(init),
        lr=3e-3,
    )
    assert json.loads((tmp_path / "run2" / "config.json").read_text())["train"]["lr"] == 3e-3


def test_init_arguments_are_checked_before_anything_is_written(
    tiny_checkpoint, tiny_dataset, tmp_path
):
    for kw, words in (
        ({"init": str(tmp_path / "missing.pt")}, "no such file"),
        ({"init": "pretrained", "preset": "paper"}, "no pretrained weights"),
        ({"init": str(tiny_checkpoint), "vgg_weights": tiny_checkpoint}, "--vgg-weights"),
        (
            {
                "init": str(tmp_path / "gone.pt"),
                "stage": "rerank",
                "from_checkpoint": tiny_checkpoint,
            },
            "no such file",
        ),
    ):
        kw.setdefault("preset", "tiny")
        with pytest.raises(EvprError, match=words):
            train_main(dataset=tiny_dataset, out=tmp_path / "d", device="cpu", **kw)
    assert not (tmp_path / "d").exists()
