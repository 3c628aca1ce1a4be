"""The serving side never imports torch, and each layer imports only the layers below it
(docs/architecture.md)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SERVING_NEVER = ["torch", "evpr.learning", "model_export"]

# module -> what importing it must never load (what it imports, and what those import)
FORBIDDEN = {
    "evpr.core.atomic": ["numpy", "cv2", "torch", "onnxruntime", "faiss", "fastapi"],
    "evpr.core.geo": ["cv2", "torch", "onnxruntime", "faiss", "fastapi"],
    "evpr.events.readers": ["torch", "onnxruntime", "faiss", "fastapi", "evpr.datasets"],
    "evpr.events.frame": ["torch", "onnxruntime", "evpr.datasets"],
    "evpr.datasets.format": ["torch", "onnxruntime", "faiss", "evpr.runtime", *SERVING_NEVER],
    "evpr.runtime.models": SERVING_NEVER,
    "evpr.runtime.index_store": SERVING_NEVER,
    "index_builder.build": [*SERVING_NEVER, "service"],
    "service.app": [*SERVING_NEVER, "index_builder"],
    "evpr.client": ["torch", "onnxruntime", "faiss", "fastapi"],
    "evpr.sequence": ["torch", "onnxruntime", "faiss", "fastapi", "cv2", "evpr.runtime"],
    "evpr.confidence.fitting": [
        "torch",
        "onnxruntime",
        "faiss",
        "fastapi",
        "cv2",
        "evpr.runtime",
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


def _imported_modules(path: Path, *packages: str) -> set[str]:
    """The ``package.*`` modules of ``packages`` that ``path`` imports anywhere: at the top,
    inside functions and under ``TYPE_CHECKING`` alike (a deferred import hides a cycle, it
    does not remove it)."""
    import ast

    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    prefixes = tuple(p + "." for p in packages)
    return {m for m in found if m.startswith(prefixes)}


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


ROOTS = ("evpr", "service", "index_builder", "model_export")
_UP_TO_RUNTIME = {"evpr.core", "evpr.events", "evpr.datasets", "evpr.sequence", "evpr.confidence"}
_APPLICATION = _UP_TO_RUNTIME | {"evpr.runtime"}

#: Each layer (a package, or a top-level module) -> the layers its modules may import: the
#: table of docs/architecture.md. A layer always imports itself, and any may import ``evpr``
#: (the package logger and the version).
LAYERS: dict[str, set[str]] = {
    "evpr.core": set(),
    "evpr.events": {"evpr.core"},
    "evpr.datasets": {"evpr.core", "evpr.events"},
    "evpr.sequence": {"evpr.core"},
    "evpr.confidence": {"evpr.core", "evpr.sequence"},
    "evpr.runtime": _UP_TO_RUNTIME,
    "index_builder": _APPLICATION,
    "service": _APPLICATION,
    "evpr.client": _APPLICATION,
    "evpr.learning": _UP_TO_RUNTIME,  # beside the runtime, not on it
    "model_export": _APPLICATION | {"evpr.learning"},
    "evpr.demo": set(),  # the top: everything (below)
    "evpr.cli": set(),  # the command: names each stage's CLI module, imports it when it runs
}
TOP = {"evpr.demo", "evpr.cli"}


def _layer_of(module: str) -> str | None:
    """The layer ``module`` belongs to (the longest matching key of LAYERS), or None."""
    hits = [k for k in LAYERS if module == k or module.startswith(k + ".")]
    return max(hits, key=len) if hits else None


def _all_modules() -> dict[str, Path]:
    out = {}
    for top in ROOTS:
        for p in (REPO / top).rglob("*.py"):
            parts = p.relative_to(REPO).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def test_every_module_has_a_layer() -> None:
    """A new folder or top-level module gets a row in LAYERS (and docs/architecture.md)."""
    homeless = sorted(m for m in _all_modules() if m != "evpr" and _layer_of(m) is None)
    assert not homeless, f"modules in no layer: {homeless}"


@pytest.mark.parametrize("layer", sorted(set(LAYERS) - TOP))
def test_layer_imports_only_layers_below(layer: str) -> None:
    """Every import of the project in the layer's modules, deferred ones included, lands in the
    layer itself or one it may import."""
    allowed = LAYERS[layer] | {layer}
    bad = []
    for module, path in sorted(_all_modules().items()):
        if _layer_of(module) != layer:
            continue
        for name in sorted(_imported_modules(path, *ROOTS)):
            target = _layer_of(name)
            if target is not None and target not in allowed:
                bad.append(f"{module} imports {name} ({target})")
    assert not bad, "\n".join(bad)
