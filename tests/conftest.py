"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REAL_EVENTS = SHARED / "real-events"


@pytest.fixture(scope="session")
def real_events_dir() -> Path:
    if not REAL_EVENTS.is_dir():
        pytest.skip(f"real recordings not found at {REAL_EVENTS}")
    return REAL_EVENTS


# --- Session-wide artifacts shared by the tests of later stages -------------------------------
# Each is built once per test session, on CPU, by the stage's own importable main(); the
# tests of a stage use the artifacts of the stages before it, as a user would.


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A small synthetic route in the dataset format (preset "tiny": a few traverses, ~1 km)."""
    from evpr.datasets.simulate import simulate

    out = tmp_path_factory.mktemp("data") / "tiny"
    return simulate(out, preset="tiny", seed=0)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory) -> Path:
    """A checkpoint of the "tiny" preset trained for a few steps on ``tiny_dataset``."""
    from evpr.learning.training.train import main as train_main

    out = tmp_path_factory.mktemp("run")
    return train_main(dataset=tiny_dataset, out=out, preset="tiny", max_steps=30, device="cpu")


@pytest.fixture(scope="session")
def tiny_models(tiny_checkpoint, tiny_dataset, tmp_path_factory) -> Path:
    """``tiny_checkpoint`` exported to a MODEL_DIR (three ONNX graphs + model.json)."""
    from model_export.export import main as export_main

    out = tmp_path_factory.mktemp("models") / "models"
    return export_main(checkpoint=tiny_checkpoint, out=out, dataset=tiny_dataset)


@pytest.fixture(scope="session")
def tiny_index(tiny_dataset, tiny_models, tmp_path_factory) -> Path:
    """The index of the daytime test-split RGB images of ``tiny_dataset``."""
    from index_builder.build import main as build_main

    out = tmp_path_factory.mktemp("index") / "index"
    return build_main(
        dataset=tiny_dataset,
        traverse="daytime",
        split="test",
        images="rgb",
        models=tiny_models,
        out=out,
    )
