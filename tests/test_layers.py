"""The serving side never imports torch, and each layer imports only the layers before it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# module -> top-level packages it must never pull in
FORBIDDEN = {
    "evpr.events.readers": [
        "torch",
        "onnxruntime",
        "faiss",
        "fastapi",
        "evpr.datasets",
        "evpr.model",
    ],
    "evpr.events.frame": ["torch", "onnxruntime", "evpr.datasets"],
    "evpr.datasets.format": ["torch", "onnxruntime", "evpr.model", "evpr.runtime"],
    "evpr.runtime.models": ["torch", "evpr.model", "evpr.training", "model_export"],
    "evpr.runtime.index_store": ["torch", "evpr.model", "evpr.training"],
    "index_builder.build": ["torch", "evpr.model", "evpr.training", "model_export", "service"],
    "service.app": ["torch", "evpr.model", "evpr.training", "model_export", "index_builder"],
    "evpr.client": ["torch", "onnxruntime", "faiss", "fastapi"],
    "evpr.sequence": ["torch", "onnxruntime", "faiss", "fastapi", "cv2", "evpr.runtime"],
}


@pytest.mark.parametrize("module", sorted(FORBIDDEN))
def test_module_does_not_import_forbidden_layers(module: str) -> None:
    code = (
        "import sys, importlib\n"
        f"importlib.import_module({module!r})\n"
        f"bad = [m for m in {FORBIDDEN[module]!r} if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"{module} imports {out.stdout.strip()}"


def test_cli_registers_every_stage() -> None:
    """Every subcommand is available in the dev install (none is an 'unavailable' stub)."""
    out = subprocess.run(
        [sys.executable, "-m", "evpr.cli", "--help"], cwd=REPO, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "unavailable" not in out.stdout, out.stdout
    from evpr.cli import STAGES

    for name in STAGES:
        assert name in out.stdout
