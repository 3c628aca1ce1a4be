"""The serving side never imports torch, and each layer imports only the layers before it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# module -> top-level packages it must never pull in
FORBIDDEN = {
    "evpr.atomic": [  # the bottom layer: standard library only
        "numpy",
        "torch",
        "cv2",
        "onnxruntime",
        "faiss",
        "fastapi",
        "evpr.events",
        "evpr.datasets",
        "evpr.model",
        "evpr.runtime",
    ],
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
    "evpr.confidence.fitting": [
        "torch",
        "onnxruntime",
        "faiss",
        "fastapi",
        "cv2",
        "evpr.runtime",
        "evpr.model",
        "evpr.training",
        "service",
    ],  # fmt: skip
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


def _imported_modules(path: Path, package: str) -> set[str]:
    """The ``package.*`` modules that ``path`` imports anywhere: at the top, inside functions
    and under ``TYPE_CHECKING`` alike (a deferred import hides a cycle, it does not remove it)."""
    import ast

    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return {m for m in found if m.startswith(package + ".")}


#: Every package of the project (a folder with an ``__init__.py``, tests aside).
PACKAGES = sorted(
    ".".join(p.parent.relative_to(REPO).parts)
    for top in ("evpr", "service", "index_builder", "model_export")
    for p in (REPO / top).glob("**/__init__.py")
)


@pytest.mark.parametrize("package", PACKAGES)
def test_package_modules_import_no_cycle(package: str) -> None:
    """The modules of a package import one another without a cycle. There were four, hidden by
    deferred imports: the simulator's world <-> textures and render <-> vehicles, the
    runtime's models <-> selection and the client's localizer <-> track."""
    root = REPO.joinpath(*package.split("."))
    modules = {f"{package}.{p.stem}": p for p in root.glob("*.py") if p.stem != "__init__"}
    graph = {m: _imported_modules(p, package) & set(modules) for m, p in modules.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle = path[path.index(n) :] + [n] if n in path else [m, n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_test_modules_have_unique_names() -> None:
    """pytest imports the test folders (no ``__init__.py``) by basename: two files of one name
    in two folders stop the whole run at collection."""
    names: dict[str, list[str]] = {}
    for p in (REPO / "tests").rglob("test_*.py"):
        names.setdefault(p.name, []).append(str(p.relative_to(REPO)))
    clashes = {n: ps for n, ps in names.items() if len(ps) > 1}
    assert not clashes, f"test files sharing a name: {clashes}"
