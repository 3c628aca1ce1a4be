"""Fixtures of the service tests: the tiny artifacts loaded once, apps on them, query windows."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from svc_helpers import mismatched_copy

from evpr.events.types import EventStream


@pytest.fixture(scope="session")
def artifacts(request) -> tuple[Path, Path, Path]:
    """(dataset, MODEL_DIR, INDEX_DIR) of the session fixtures."""
    return (
        request.getfixturevalue("tiny_dataset"),
        request.getfixturevalue("tiny_models"),
        request.getfixturevalue("tiny_index"),
    )


@pytest.fixture(scope="session")
def models_dir(artifacts) -> Path:
    return artifacts[1]


@pytest.fixture(scope="session")
def index_dir(artifacts) -> Path:
    return artifacts[2]


@pytest.fixture(scope="session")
def resources(models_dir, index_dir):
    """The models and index loaded once (one ONNX Runtime thread: CI has 2 cores)."""
    from service.resources import load_resources

    return load_resources(models_dir, index_dir, ort_threads=1)


@pytest.fixture(scope="session")
def windows(artifacts) -> list[tuple[object, EventStream]]:
    """(sample, 25 ms event window ending at the sample) of every daytime test sample."""
    from evpr.datasets.format import Dataset

    ds = Dataset.open(artifacts[0])
    arch = ds.events("daytime")
    out = []
    for s in ds.samples("daytime", split="test"):
        win = arch.event_window(s.t_us, 25_000)
        if len(win) >= 50:
            out.append((s, win))
    assert out, "no daytime test window with events"
    return out


@pytest.fixture(scope="session")
def window(windows) -> EventStream:
    """The busiest of the first few query windows."""
    return max((w for _, w in windows[:5]), key=len)


@pytest.fixture(scope="session")
def mismatched_index(index_dir, tmp_path_factory) -> Path:
    return mismatched_copy(index_dir, tmp_path_factory.mktemp("mismatch") / "index")


@pytest.fixture
def make_app(resources, models_dir, index_dir):
    """``make_app(**settings)``: an app on the shared resources. It re-ranks by default
    (``default_rerank=True``) whatever the tiny model's val recommended, so that the tests of
    the re-ranking path do not depend on how its training went; pass ``default_rerank=None``
    for the model's own default."""
    from service.app import create_app
    from service.settings import Settings

    def make(**kw):
        kw.setdefault("default_rerank", True)
        settings = Settings(models_dir=models_dir, index_dir=index_dir, ort_threads=1, **kw)
        return create_app(settings, resources=resources)

    return make


@pytest.fixture
def client(make_app):
    with TestClient(make_app()) as c:
        yield c
