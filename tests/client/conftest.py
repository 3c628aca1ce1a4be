"""Fixtures of the client tests: the real app on the tiny artifacts, and a query window."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def client_artifacts(request) -> tuple[Path, Path, Path]:
    return (
        request.getfixturevalue("tiny_dataset"),
        request.getfixturevalue("tiny_models"),
        request.getfixturevalue("tiny_index"),
    )


@pytest.fixture(scope="session")
def app(client_artifacts):
    """The service app (``service.app.create_app``) on the tiny models and index."""
    from service.app import create_app
    from service.resources import load_resources
    from service.settings import Settings

    _, models, index = client_artifacts
    res = load_resources(models, index, ort_threads=1)
    settings = Settings(models_dir=models, index_dir=index, api_key="k3y", default_rerank=True)
    return create_app(settings, resources=res)


@pytest.fixture(scope="session")
def query(client_artifacts):
    """The 25 ms window of events before the first daytime test sample with enough events."""
    from evpr.datasets.format import Dataset

    ds = Dataset.open(client_artifacts[0])
    arch = ds.events("daytime")
    for s in ds.samples("daytime", split="test"):
        win = arch.event_window(s.t_us, 25_000)
        if len(win) >= 50:
            return win
    pytest.fail("no daytime test window with events")
