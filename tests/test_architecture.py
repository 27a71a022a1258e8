"""The package layering of docs/architecture.md, checked on the source (function-level imports
included): no import cycle, no import of a higher layer, runtime code imports no experiment or
report code, no module over 600 lines, and the core free of ROS."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geocond_core", "geocond_ros")
MAX_LINES = 600

#: Layers of the core, lowest first; a module may import its own layer and those below.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("geocond_core", "geocond_core.errors", "geocond_core.checks", "geocond_core.safe_io",
     "geocond_core.executors", "geocond_core.metrics"),
    ("geocond_core.geometry",),
    ("geocond_core.prediction", "geocond_core.pairtable"),
    ("geocond_core.backbones",),
    ("geocond_core.learn",),
    ("geocond_core.control",),
    ("geocond_core.data", "geocond_core.evaluation"),
    ("geocond_core.experiments",),
    ("geocond_core.reports",),
    ("geocond_core.cli",),
    ("geocond_ros",),
)
#: What the nodes run: none of it may reach experiment or report code, even through a function-level import.
RUNTIME_ROOTS = ("geocond_core.control.decisions", "geocond_ros.nodes", "geocond_ros.edges", "geocond_ros.conversions")
NOT_RUNTIME = ("geocond_core.experiments", "geocond_core.reports", "geocond_core.cli")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = p
    return mods


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Modules of ours that ``name`` imports anywhere in its body (resolved to a module of MODULES)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{name}: relative import of {node.module}"
            targets = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        for t in targets:
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):
                out.add(t)
    return out


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> int:
    best, depth = -1, -1
    for k, members in enumerate(LAYERS):
        for m in members:
            if (name == m or name.startswith(m + ".")) and len(m) > depth:
                best, depth = k, len(m)
    return best


def test_every_module_has_a_layer():
    assert [m for m in MODULES if _layer(m) < 0] == []


def test_no_module_imports_a_higher_layer():
    bad = [f"{a} (layer {_layer(a)}) imports {b} (layer {_layer(b)})"
           for a, deps in GRAPH.items() for b in deps if _layer(b) > _layer(a)]
    assert bad == []


def test_no_import_cycle():
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    # A package's __init__ re-exporting its submodules is not a cycle of code.
    assert [c for c in cycles if not _package_reexport(c)] == []


def _package_reexport(comp: list[str]) -> bool:
    pkgs = [m for m in comp if MODULES[m].name == "__init__.py"]
    return len(pkgs) == 1 and all(m.startswith(pkgs[0] + ".") or m == pkgs[0] for m in comp) and all(
        pkgs[0] not in GRAPH[m] for m in comp if m != pkgs[0])


def _closure(roots: tuple[str, ...]) -> set[str]:
    seen: set[str] = set()
    todo = [m for m in MODULES if any(m == r or m.startswith(r + ".") for r in roots)]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(GRAPH[m])
    return seen


def test_runtime_imports_no_experiment_or_report_code():
    reach = _closure(RUNTIME_ROOTS)
    assert sorted(m for m in reach if m.startswith(NOT_RUNTIME)) == []


def test_core_imports_no_ros():
    bad = []
    for name, path in MODULES.items():
        if name.startswith("geocond_core"):
            for node in ast.walk(ast.parse(path.read_text())):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
                bad += [f"{name}: {m}" for m in mods if m.split(".")[0] in ("rclpy", "geocond_ros", "rosbags", "msg_defs")]
    assert bad == []


@pytest.mark.parametrize("name", sorted(MODULES))
def test_module_size(name):
    n = len(MODULES[name].read_text().splitlines())
    assert n <= MAX_LINES, f"{MODULES[name].relative_to(ROOT)}: {n} lines > {MAX_LINES}"
