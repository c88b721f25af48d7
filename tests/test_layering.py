"""The layering as a test: schemas <- models <- common <- services <- launcher and bench.

Every import of every non-test module of the project (module level and inside
functions, read from the source with ``ast``) is checked: a package may import only
packages of a lower layer or its own; a service never imports another service.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: layer rank of each top-level package of the project; launch.py is the launcher's
LAYERS = {"schemas": 0, "models": 1, "common": 2, "services": 3, "launcher": 4, "launch": 4,
          "bench": 5}
SOURCE_DIRS = ("schemas", "models", "common", "services", "launcher", "bench")
MAX_LINES = 500  # the "no non-test file over about 500 lines"


def project_modules() -> list[Path]:
    """Every non-test Python file of the project."""
    files = [ROOT / "launch.py"]
    for d in SOURCE_DIRS:
        files += sorted((ROOT / d).rglob("*.py"))
    return [f for f in files if f.exists()]


def module_name(path: Path) -> str:
    """Dotted module name of a source file: services/planner/node.py -> services.planner.node."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """(line, dotted name) of every project import in ``path`` (or in ``source`` as if it
    were that file), relative ones resolved."""
    text = path.read_text() if source is None else source
    tree = ast.parse(text, filename=str(path))
    own = module_name(path).split(".")
    package = own if path.name == "__init__.py" else own[:-1]
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
    return [(line, n) for line, n in out if n.split(".")[0] in LAYERS]


def violations(path: Path, imports: list[tuple[int, str]]) -> list[str]:
    """The layering rules broken by the imports of one module."""
    me = module_name(path).split(".")
    rank = LAYERS[me[0]]
    bad = []
    for line, name in imports:
        other = name.split(".")
        where = f"{path.relative_to(ROOT)}:{line} imports {name}"
        if LAYERS[other[0]] > rank:
            bad.append(f"{where} (a higher layer)")
        elif (me[0] == other[0] == "services" and len(me) > 1 and len(other) > 1
              and me[1] != other[1]):
            bad.append(f"{where} (another service)")
    return bad


def test_the_project_respects_its_layers() -> None:
    bad = [v for f in project_modules() for v in violations(f, imported_modules(f))]
    assert not bad, "layering violations:\n" + "\n".join(bad)


def test_no_source_file_is_over_the_size_limit() -> None:
    big = {str(f.relative_to(ROOT)): n for f in project_modules()
           if (n := len(f.read_text().splitlines())) > MAX_LINES}
    assert not big, f"files over {MAX_LINES} lines: {big}"


@pytest.mark.parametrize("source, module, expected", [
    ("from services.planner import node\n", "models/x.py", ["a higher layer"]),
    ("import common.bus\n", "schemas/x.py", ["a higher layer"]),
    ("def f():\n    from launcher import cli\n", "services/sim/x.py", ["a higher layer"]),
    ("from services.vision.detector import detect\n", "services/estimator/x.py",
     ["another service"]),
    ("from ..planner import online\n", "services/controller/x.py", ["another service"]),
    ("from services.planner.online import x\n", "services/planner/node.py", []),
    ("from models.camera import project\nimport numpy\n", "common/x.py", []),
    ("from launcher.cli import main\n", "bench/x.py", []),
    ("from bench import report\n", "launcher/x.py", ["a higher layer"]),
])
def test_the_checker_finds_each_kind_of_violation(source: str, module: str,
                                                  expected: list[str]) -> None:
    """The rules themselves, on small fake modules (so the test above can fail)."""
    path = ROOT / module
    found = violations(path, imported_modules(path, source))
    assert len(found) == len(expected), found
    for kind, v in zip(expected, found, strict=True):
        assert kind in v


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (a package import names its __init__)."""
    modules = {module_name(f): f for f in project_modules()}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for _, imported in imported_modules(path):
            parts = imported.split(".")
            while parts and ".".join(parts) not in modules:
                parts.pop()  # 'from pkg.mod import name' names pkg.mod, not pkg.mod.name
            if parts and ".".join(parts) != name:
                targets.add(".".join(parts))
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph`` (each as a closed path), by depth-first search."""
    found, state, stack = [], {}, []

    def visit(node: str) -> None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                found.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def test_no_import_cycles() -> None:
    """No two modules import each other, directly or round a loop, not even inside a
    function (a lazy import that hides a cycle counts); a package's __init__ that
    re-exports its own modules is not a cycle."""
    graph = import_graph()
    for pkg in graph:  # __init__ re-exports: drop the edges from a package into itself
        graph[pkg] = {t for t in graph[pkg] if not t.startswith(pkg + ".")}
    assert not cycles(graph), cycles(graph)


def test_the_cycle_finder_finds_a_loop() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
