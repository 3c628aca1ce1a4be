"""Checkpoint round trip and error handling."""

from __future__ import annotations

import pytest
import torch

from evpr.core.errors import ModelError
from evpr.core.preprocess import default_spec
from evpr.learning.model import load_checkpoint
from evpr.learning.model.checkpoint import FORMAT, read_checkpoint, save_checkpoint
from evpr.learning.model.config import get_preset
from evpr.learning.model.network import CrossModalNet


def test_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = get_preset("tiny", database_modality="aps")
    net = CrossModalNet(cfg).eval()
    spec = default_spec(cfg.input_width, cfg.input_height, 346, 260, {"window_us": 25000})
    path = save_checkpoint(
        tmp_path / "c.pt", net, epoch=3, metrics={"mean_r1": 0.5}, preprocess=spec
    )
    model, meta = load_checkpoint(path, "cpu")
    assert meta["format"] == FORMAT and meta["epoch"] == 3 and meta["metrics"]["mean_r1"] == 0.5
    assert meta["config"] == cfg.to_dict() and meta["preprocess"] == spec
    assert meta["modality"] == {"query": "event", "database": "aps"}
    assert "state_dict" not in meta and not model.training
    x = torch.randn(2, 1, cfg.input_height, cfg.input_width)
    for a, b in zip(net.event_branch(x), model.event_branch(x), strict=True):
        torch.testing.assert_close(a, b)
    q, c = torch.randn(2, cfg.cls_dim), torch.randn(2, 4, cfg.cls_dim)
    torch.testing.assert_close(net.reranker(q, c), model.reranker(q, c))
    assert not list(tmp_path.glob("*.tmp-*"))  # atomic write left nothing behind


def test_default_preprocess_spec(tmp_path):
    cfg = get_preset("tiny")
    save_checkpoint(tmp_path / "c.pt", CrossModalNet(cfg))
    spec = read_checkpoint(tmp_path / "c.pt")["preprocess"]
    assert spec["event"]["width"] == cfg.input_width and spec["image"]["height"] == cfg.input_height


def test_bad_files(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="cannot read"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="not an evpr checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    net = CrossModalNet(get_preset("tiny"))
    save_checkpoint(tmp_path / "c.pt", net)
    ck = torch.load(tmp_path / "c.pt", weights_only=False)
    ck["config"]["num_clusters"] = 5
    torch.save(ck, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match="do not match"):
        load_checkpoint(tmp_path / "mismatch.pt")
