"""Helpers of the index builder tests: a toy MODEL_DIR (hand-made ONNX graphs, no torch), a
folder of small images with a CSV, and a small dataset."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from evpr.core.hashing import sha256_file
from evpr.core.preprocess import default_spec
from evpr.datasets.writer import DatasetWriter

W, H = 32, 24  # toy network input
GRID = 4  # average-pooled to GRID x GRID cells per channel
RETR_DIM, CLS_DIM = 24, 8


def _branch(name: str, channels: int, seed: int) -> onnx.ModelProto:
    """x (B,C,H,W) -> AveragePool to 4x4 -> flatten -> (L2-normalised W1 x, W2 x)."""
    rng = np.random.default_rng(seed)
    d_in = channels * GRID * GRID
    w1 = numpy_helper.from_array(rng.normal(size=(d_in, RETR_DIM)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.normal(size=(d_in, CLS_DIM)).astype(np.float32), "w2")
    nodes = [
        helper.make_node(
            "AveragePool",
            [name],
            ["pooled"],
            kernel_shape=[H // GRID, W // GRID],
            strides=[H // GRID, W // GRID],
        ),
        helper.make_node("Flatten", ["pooled"], ["flat"], axis=1),
        helper.make_node("MatMul", ["flat", "w1"], ["r"]),
        helper.make_node("LpNormalization", ["r"], ["retrieval"], axis=1, p=2),
        helper.make_node("MatMul", ["flat", "w2"], ["classification"]),
    ]
    graph = helper.make_graph(
        nodes,
        f"toy_{name}",
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", channels, H, W])],
        [
            helper.make_tensor_value_info("retrieval", TensorProto.FLOAT, ["B", RETR_DIM]),
            helper.make_tensor_value_info("classification", TensorProto.FLOAT, ["B", CLS_DIM]),
        ],
        [w1, w2],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)


def _reranker() -> onnx.ModelProto:
    """scores (B,K) = <query (B,F), candidates (B,K,F)>."""
    axes = numpy_helper.from_array(np.array([1], np.int64), "axes")
    red = numpy_helper.from_array(np.array([-1], np.int64), "red")
    nodes = [
        helper.make_node("Unsqueeze", ["query", "axes"], ["q3"]),
        helper.make_node("Mul", ["q3", "candidates"], ["prod"]),
        helper.make_node("ReduceSum", ["prod", "red"], ["scores"], keepdims=0),
    ]
    graph = helper.make_graph(
        nodes,
        "toy_reranker",
        [
            helper.make_tensor_value_info("query", TensorProto.FLOAT, ["B", CLS_DIM]),
            helper.make_tensor_value_info("candidates", TensorProto.FLOAT, ["B", "K", CLS_DIM]),
        ],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["B", "K"])],
        [axes, red],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)


def write_toy_models(out: Path, seed: int = 0) -> Path:
    """A MODEL_DIR with the three graphs and a model.json as ``evpr export`` writes it."""
    out.mkdir(parents=True, exist_ok=True)
    graphs = {
        "event_branch.onnx": _branch("frame", 1, seed),
        "image_branch.onnx": _branch("image", 3, seed + 1),
        "reranker.onnx": _reranker(),
    }
    for name, model in graphs.items():
        onnx.checker.check_model(model)
        onnx.save(model, out / name)
    meta = {
        "format": "evpr-models/1",
        "preset": "toy",
        "config": {},
        "preprocess": default_spec(W, H),
        "retrieval_dim": RETR_DIM,
        "cls_dim": CLS_DIM,
        "opset": 17,
        "files": {name: sha256_file(out / name) for name in graphs},
        "checkpoint": {"path": None, "sha256": None},
        "quantized": False,
        "created": "2024-01-01T00:00:00+00:00",
        "evpr_version": "test",
    }
    (out / "model.json").write_text(json.dumps(meta, indent=1))
    return out


def write_images(folder: Path, n: int, seed: int = 0, size=(40, 30)) -> list[Path]:
    """``n`` PNGs of distinct random blocky patterns (so descriptors differ)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        small = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
        img = cv2.resize(small, size, interpolation=cv2.INTER_NEAREST)
        p = folder / f"img{i:04d}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def write_csv(
    path: Path, rows: list[dict], columns=("path", "lat", "lon", "id", "timestamp")
) -> Path:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def image_db(root: Path, n: int, seed: int = 0) -> Path:
    """A folder of ``n`` images and ``db.csv`` (relative paths, ids, timestamps)."""
    write_images(root / "imgs", n, seed)
    rows = [
        {
            "path": f"imgs/img{i:04d}.png",
            "lat": -27.0 + i * 1e-4,
            "lon": 153.0,
            "id": f"p{i}",
            "timestamp": 1000 + i,
        }
        for i in range(n)
    ]
    return write_csv(root / "db.csv", rows)


def small_dataset(root: Path, n: int = 12) -> Path:
    """Two traverses of ``n`` samples; splits alternate train/test; images encode the index."""
    with DatasetWriter(root, "toyds", (64, 48), (40, 30), {"source": "test"}) as w:
        for t, name in enumerate(("daytime", "night")):
            tw = w.traverse(name)
            for i in range(n):
                rng = np.random.default_rng(100 * t + i)
                img = np.kron(rng.integers(0, 256, (6, 8, 3)), np.ones((5, 5, 1))).astype(np.uint8)
                tw.add_sample(
                    1000 * (i + 1),
                    -27 + i * 1e-4,
                    153.0,
                    img,
                    img[..., 1],
                    ("train", "test")[i % 2],
                )
    return root
