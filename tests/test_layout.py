"""The package's shape (docs/ARCHITECTURE.md): no import cycle, no module over ~500 lines, no
cityweaver module imported inside a function except where the layout says so, no print()."""

from __future__ import annotations

import ast
from pathlib import Path

import grimp

PACKAGE = Path(__file__).resolve().parent.parent / "cityweaver"
MAX_LINES = 500
# the lazy loaders: the CLI's command table and the generation methods' registry (importlib)
# modules that import by name on purpose: the commands, the generation methods, and the CityGML
# reader (lxml) behind open_buildings, each loaded only by the run that needs it (start-up)
LAZY_LOADERS = {"cli/__init__.py", "generate/methods.py", "io/inputs.py"}


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_no_import_cycle() -> None:
    graph = grimp.build_graph("cityweaver")
    edges = {m: {d for d in graph.find_modules_directly_imported_by(m)
                 if d.startswith("cityweaver")} for m in graph.modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for m in sorted(edges):
        if m not in index:
            visit(m)
    assert cycles == []


def test_no_module_over_500_lines() -> None:
    long = {str(p.relative_to(PACKAGE)): n for p in _modules()
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert long == {}


def test_no_function_level_import_of_the_package_and_no_print() -> None:
    found = []
    for path in _modules():
        rel = str(path.relative_to(PACKAGE))
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                        "cityweaver"):
                    found.append(f"{rel}:{node.lineno} imports {node.module}")
                if isinstance(node, ast.Import) and any(a.name.startswith("cityweaver")
                                                        for a in node.names):
                    found.append(f"{rel}:{node.lineno} imports cityweaver")
                if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "print":
                    found.append(f"{rel}:{node.lineno} prints")
                if (isinstance(node, ast.Call) and getattr(node.func, "attr", "") ==
                        "import_module" and rel not in LAZY_LOADERS):
                    found.append(f"{rel}:{node.lineno} imports by name")
    assert found == []
