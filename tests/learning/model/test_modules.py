"""Shapes and invariants of the network modules (tiny preset), and one paper-preset step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evpr.core.errors import ModelError
from evpr.learning.model.backbone import VGGBackbone, load_vgg16_weights
from evpr.learning.model.cbp import CompactBilinearPooling, Reranker
from evpr.learning.model.config import PRESETS, ModelConfig, get_preset
from evpr.learning.model.heads import ClassificationHead, RetrievalHead
from evpr.learning.model.netvlad import NetVLAD
from evpr.learning.model.network import Branch, CrossModalNet


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return get_preset("tiny")


def test_config_roundtrip_and_overrides():
    for cfg in PRESETS.values():
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    c = get_preset("lite", num_clusters=8, query_modality="rgb")
    assert c.num_clusters == 8 and c.retrieval_dim == 8 * c.vlad_dim and c.query_channels == 3
    with pytest.raises(ModelError, match="nope"):
        get_preset("lite", nope=1)
    with pytest.raises(ModelError, match="query_modality"):
        get_preset("lite", query_modality="lidar")
    with pytest.raises(ModelError, match="unknown preset"):
        get_preset("huge")


def test_paper_preset_numbers():
    p = PRESETS["paper"]
    assert (p.input_width, p.input_height) == (346, 260)  # Sec. III-F
    assert p.backbone_channels == 512 and sum(c != "M" for c in p.backbone) == 13  # conv5_3
    assert (p.num_clusters, p.vlad_dim, p.retrieval_dim) == (64, 512, 32768)
    assert (p.cls_dim, p.sketch_dim) == (4096, 1024)


def test_shapes_of_every_module(tiny):
    h, w = tiny.input_height, tiny.input_width
    bb = VGGBackbone(1, tiny.backbone, tiny.batch_norm)
    f = bb(torch.randn(2, 1, h, w))
    assert f.shape == (2, bb.out_channels, *bb.output_size(h, w)) == (2, 16, 12, 16)
    retr = RetrievalHead(16, tiny.retr_channels, tiny.num_clusters, tiny.vlad_dim)
    assert retr(f).shape == (2, tiny.retrieval_dim)
    cls = ClassificationHead(16, tiny.cls_channels, tiny.cls_pool, tiny.cls_dim)
    assert cls(f).shape == (2, tiny.cls_dim)
    br = Branch(tiny, 3)
    r, c = br(torch.randn(3, 3, h, w))
    assert r.shape == (3, tiny.retrieval_dim) and c.shape == (3, tiny.cls_dim)
    net = CrossModalNet(tiny)
    assert net.event_branch.in_channels == 1 and net.image_branch.in_channels == 3
    out = net(torch.randn(2, 1, h, w), torch.randn(2, 3, h, w))
    assert [tuple(o.shape) for o in out] == [(2, 64), (2, 32), (2, 64), (2, 32), (2,)]
    rr = net.reranker(torch.randn(2, tiny.cls_dim), torch.randn(2, 5, tiny.cls_dim))
    assert rr.shape == (2, 5)
    # forward(q, c)[:, k] is pair(q, c[:, k]), up to float32 rounding: the batched FFT and
    # matmuls of 5 candidates round differently from those of one (1.2e-5 on a logit of 0.7
    # was seen, over float32's default rtol of 1.3e-6)
    torch.manual_seed(0)
    q, cand = torch.randn(2, tiny.cls_dim), torch.randn(2, 5, tiny.cls_dim)
    torch.testing.assert_close(
        net.reranker(q, cand)[:, 3], net.reranker.pair(q, cand[:, 3]), rtol=1e-4, atol=1e-5
    )


def test_baseline_modalities(tiny):
    net = CrossModalNet(get_preset("tiny", query_modality="event", database_modality="event"))
    assert net.image_branch.in_channels == 1
    net = CrossModalNet(get_preset("tiny", query_modality="aps", database_modality="aps"))
    assert net.event_branch.in_channels == 3


def test_netvlad_normalisation():
    torch.manual_seed(1)
    k, d = 4, 8
    nv = NetVLAD(d, k, d)
    v = nv(torch.randn(3, d, 5, 6))
    assert v.shape == (3, k * d)
    np.testing.assert_allclose(v.norm(dim=1).detach().numpy(), 1.0, rtol=1e-5)
    # intra-normalised: every cluster block has the same norm, 1/sqrt(K) after the final L2
    blocks = v.reshape(3, k, d).norm(dim=2).detach().numpy()
    np.testing.assert_allclose(blocks, 1 / np.sqrt(k), rtol=1e-5)
    nv2 = NetVLAD(12, k, d)  # projection when in_channels != dim
    assert nv2(torch.randn(2, 12, 4, 4)).shape == (2, k * d)


def test_netvlad_init_from_kmeans():
    rng = np.random.default_rng(0)
    centres = np.eye(4, 8, dtype=np.float32) * 3
    desc = np.concatenate([c + 0.05 * rng.standard_normal((200, 8)) for c in centres])
    desc = (desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)
    nv = NetVLAD(8, 4, 8)
    nv.init_from_descriptors(desc, seed=0)
    got = nv.centroids.detach().numpy()
    # each true centre is matched by one k-means centre
    dist = np.linalg.norm(got[:, None] - np.eye(4, 8)[None], axis=2)
    assert dist.min(axis=0).max() < 0.1
    # the soft assignment picks the nearest centre, sharply
    x = torch.from_numpy(desc[::200].copy())[:, :, None, None]  # one per cluster
    a = torch.softmax(nv.assign(x).flatten(1), dim=1).detach().numpy()
    assert (a.max(axis=1) > 0.9).all()
    assert sorted(a.argmax(axis=1).tolist()) == [0, 1, 2, 3]
    with pytest.raises(ModelError):
        nv.init_from_descriptors(desc[:2])


def test_cbp_equals_count_sketch_and_circular_convolution():
    n, m = 20, 16
    cbp = CompactBilinearPooling(n, m, seed=3)
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((2, n)), rng.standard_normal((2, n))
    got = cbp(torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32))
    ha, sa = cbp.hash_a.numpy(), cbp.sign_a.numpy()
    hb, sb = cbp.hash_b.numpy(), cbp.sign_b.numpy()
    for r in range(2):
        pa, pb = np.zeros(m), np.zeros(m)
        for i in range(n):  # Count Sketch: y[h(i)] += s(i) x[i]
            pa[ha[i]] += sa[i] * a[r, i]
            pb[hb[i]] += sb[i] * b[r, i]
        conv = np.array([sum(pa[j] * pb[(k - j) % m] for j in range(m)) for k in range(m)])
        np.testing.assert_allclose(got[r].numpy(), conv, rtol=1e-4, atol=1e-4)
    # the hashes are fixed by the seed and travel in the state dict
    other = CompactBilinearPooling(n, m, seed=4)
    other.load_state_dict(cbp.state_dict())
    torch.testing.assert_close(other.sketch_a, cbp.sketch_a)
    assert set(cbp.state_dict()) == {"hash_a", "sign_a", "hash_b", "sign_b"}


def test_reranker_is_trainable():
    torch.manual_seed(0)
    rr = Reranker(8, 16, [16, 8])
    q, c = torch.randn(4, 8), torch.randn(4, 3, 8)
    rr(q, c).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in rr.parameters())


def test_trace_readout_reads_the_dot_product():
    """w . CBP(a, b) = a . b up to hash collisions (rare with m >> n)."""
    torch.manual_seed(0)
    rr = Reranker(8, 4096, [16, 8], init="trace")
    a = torch.nn.functional.normalize(torch.randn(6, 8), dim=1)
    b = torch.nn.functional.normalize(torch.randn(6, 8), dim=1)
    w = rr.trace_readout()
    torch.testing.assert_close(rr.cbp(a, b) @ w, (a * b).sum(1), atol=1e-4, rtol=1e-4)
    # the initialised MLP is gain * (cos - 0.5) (the other hidden units start silent)
    torch.testing.assert_close(rr.pair(a, b), 8.0 * ((a * b).sum(1) - 0.5), atol=1e-3, rtol=1e-3)
    assert (rr.pair(a, a) > rr.pair(a, b)).all()
    with pytest.raises(ValueError):
        Reranker(8, 16, [16, 8], init="other")


def test_shared_branches(tiny):
    cfg = get_preset("tiny", query_modality="rgb", database_modality="rgb", share_branches=True)
    net = CrossModalNet(cfg)
    assert net.image_branch is net.event_branch
    clone = CrossModalNet(cfg)
    clone.load_state_dict(net.state_dict())
    x = torch.randn(2, 3, cfg.input_height, cfg.input_width)
    clone.eval(), net.eval()
    torch.testing.assert_close(clone.image_branch(x)[0], net.event_branch(x)[0])
    with pytest.raises(ModelError):
        get_preset("tiny", share_branches=True)  # event -> rgb: two modalities


def test_load_vgg16_weights(tmp_path, tiny):
    rgb = VGGBackbone(3, tiny.backbone, batch_norm=False)
    path = tmp_path / "vgg.pth"
    torch.save({k: v for k, v in rgb.state_dict().items()}, path)
    ev = VGGBackbone(1, tiny.backbone, batch_norm=False)
    assert load_vgg16_weights(ev, path) == len(rgb.state_dict())
    w0 = rgb.state_dict()["features.0.weight"].sum(dim=1, keepdim=True)
    torch.testing.assert_close(ev.state_dict()["features.0.weight"], w0)
    torch.testing.assert_close(
        ev.state_dict()["features.3.weight"], rgb.state_dict()["features.3.weight"]
    )
    with pytest.raises(ModelError):
        load_vgg16_weights(ev, tmp_path / "missing.pth")


def test_paper_preset_forward_backward():
    """The full paper network (VGG16, K=64 x D=512, 4096 -> CBP 1024) runs one training step;
    the input is shrunk to 64x48 to keep the test fast (the structure is unchanged)."""
    torch.manual_seed(0)
    cfg = get_preset("paper", input_width=64, input_height=48)
    net = CrossModalNet(cfg)
    q = torch.randn(1, 1, 48, 64)
    d = torch.randn(2, 3, 48, 64)
    q_retr, q_cls = net.event_branch(q)
    d_retr, d_cls = net.image_branch(d)
    assert q_retr.shape == (1, 32768) and q_cls.shape == (1, 4096)
    loss = torch.relu((q_retr - d_retr[0]).norm() - (q_retr - d_retr[1]).norm() + 0.1)
    loss = loss + net.reranker(q_cls, d_cls[None]).sigmoid().sum()
    loss.backward()
    g = net.event_branch.backbone.features[0].weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_netvlad_centering_running():
    """center_mode="running": training subtracts the (just updated, detached) running mean."""
    torch.manual_seed(2)
    nv = NetVLAD(8, 4, 8, center=True, center_mode="running")
    x = torch.randn(6, 8, 5, 5) + 2.0
    raw = nv.intra_normalised(x)
    nv.set_center(raw[:3])
    nv.train()
    y = nv(x)
    rm = 0.9 * raw[:3].mean(0) + 0.1 * raw.mean(0)
    torch.testing.assert_close(nv.running_mean, rm)
    torch.testing.assert_close(y, torch.nn.functional.normalize(raw - rm, dim=1))
    nv.eval()
    torch.testing.assert_close(nv(x), y)  # the same function in both modes
    with pytest.raises(ModelError):
        NetVLAD(8, 4, 8, center=True, center_mode="other")


def test_netvlad_centering_batch():
    torch.manual_seed(2)
    nv = NetVLAD(8, 4, 8, center=True)  # the default: the batch mean in training
    x = torch.randn(6, 8, 5, 5) + 2.0  # a common component
    raw = nv.intra_normalised(x)
    assert "running_mean" in nv.state_dict()
    nv.train()
    y = nv(x)
    # training: centred by the batch mean, then L2-normalised
    want = torch.nn.functional.normalize(raw - raw.mean(0), dim=1)
    torch.testing.assert_close(y, want)
    torch.testing.assert_close(nv.running_mean, 0.1 * raw.mean(0))  # momentum 0.1 from zero
    nv.set_center(raw)
    nv.eval()
    torch.testing.assert_close(nv(x), want)  # eval: the running mean
    np.testing.assert_allclose(nv(x[:1]).norm(dim=1).detach().numpy(), 1.0, rtol=1e-5)


@pytest.mark.parametrize("cls_input", ["backbone", "retrieval"])
def test_classification_input(tiny, cls_input):
    """``cls_input`` picks what the classification head reads: the backbone maps (the paper)
    or the retrieval head's local features (NetVLAD's input); the descriptor is the same
    function either way, and ``heads_from_backbone`` gives exactly the head's input."""
    cfg = ModelConfig.from_dict({**tiny.to_dict(), "cls_input": cls_input})
    torch.manual_seed(0)
    branch = Branch(cfg, 1).eval()
    x = torch.randn(3, 1, cfg.input_height, cfg.input_width)
    with torch.no_grad():
        desc, cls = branch(x)
        feat = branch.backbone(x)
        d2, head_in = branch.heads_from_backbone(feat)
        none, head_in2 = branch.heads_from_backbone(feat, descriptor=False)
        local = branch.retrieval.local_features(feat)
    expected_in = feat if cls_input == "backbone" else local
    assert head_in.shape[1] == cfg.cls_in_channels
    torch.testing.assert_close(head_in, expected_in)
    torch.testing.assert_close(head_in2, expected_in)
    assert none is None
    torch.testing.assert_close(d2, desc)
    torch.testing.assert_close(desc, branch.retrieval(feat))
    torch.testing.assert_close(desc, branch.retrieval.netvlad.pool(local))
    torch.testing.assert_close(cls, branch.classification(expected_in))
    with pytest.raises(ModelError, match="cls_input"):
        get_preset("tiny", cls_input="pixels")


@pytest.mark.parametrize(("in_dim", "sketch", "hidden"), [(64, 512, [128, 32]), (32, 33, [16, 8])])
@pytest.mark.parametrize("init", ["trace", "random"])
def test_dense_reranker_is_the_fft_reranker(in_dim, sketch, hidden, init):
    """The export form (FFTs folded into matrices) computes the FFT module's logits, for an
    even and an odd sketch size, and follows the module's trained weights."""
    from evpr.learning.model.cbp import DenseReranker, Reranker

    torch.manual_seed(0)
    r = Reranker(in_dim, sketch, hidden, seed=3, init=init).eval()
    with torch.no_grad():
        for p in r.mlp.parameters():  # as after training: no weight left at its start
            p.add_(0.05 * torch.randn_like(p))
    q = torch.nn.functional.normalize(torch.randn(4, in_dim), dim=-1)
    c = torch.nn.functional.normalize(torch.randn(4, 7, in_dim), dim=-1)
    with torch.no_grad():
        want, got = r(q, c), DenseReranker(r)(q, c)
    assert got.shape == (4, 7)
    assert torch.allclose(got, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
