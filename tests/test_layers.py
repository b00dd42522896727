"""The package's import structure: no circle, and no lower layer importing a higher one. Imports are read
from the source (function-level ones included, `if TYPE_CHECKING:` blocks left out), so a lazy import
cannot hide a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import tread_local

PACKAGE = Path(tread_local.__file__).parent

# Lowest first. A module belongs to the first layer that names it or a package above it; every module
# of a layer imports only modules of its own layer or of lower ones. What no layer names (the runner,
# the executors, the exports, the CLI...) sits on top and may import anything. Above them all, `testing` (the test
# data writers, for the tests and the benchmarks) may import anything and nothing of the package imports it.
LAYERS: list[tuple[str, set[str]]] = [
    ("vocabulary", {"errors", "paths", "atomic", "query", "episodes", "schemas", "lock", "backends.options", "show"}),
    ("data", {"families", "cards", "prompts", "formats", "kinematics.signals", "kinematics.changepoints", "tf_child"}),
    ("engines", {"backends"}),
    ("settings", {"config", "video", "repair", "labels", "cache"}),
]


def _modules() -> dict[str, Path]:
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules `path` imports ('' is the package itself)."""
    tree = ast.parse(path.read_text())
    skipped = {
        id(inner)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for inner in ast.walk(node)
    }
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("tread_local"):
            base = node.module.removeprefix("tread_local").lstrip(".")
            for alias in node.names:
                sub = f"{base}.{alias.name}".lstrip(".")
                found.add(sub if sub in modules else base)
        elif isinstance(node, ast.Import):
            found |= {
                a.name.removeprefix("tread_local").lstrip(".") for a in node.names if a.name.startswith("tread_local")
            }
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, modules) & modules.keys() for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import graph's strongly connected components of more than one module, or a module importing itself."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for target in sorted(graph[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph[node]:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def layer(module: str) -> int:
    for n, (_, names) in enumerate(LAYERS):
        if any(module == name or module.startswith(name + ".") for name in names):
            return n
    return len(LAYERS)


def test_the_package_has_no_import_circle():
    assert _cycles(_graph()) == []


def test_the_circle_finder_finds_one():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"a"}}) == [["a"]] and _cycles({"a": {"b"}, "b": set()}) == []


def _layer_name(module: str) -> str:
    return LAYERS[layer(module)][0] if layer(module) < len(LAYERS) else "top"


def test_no_lower_layer_imports_a_higher_one():
    upward = [
        f"{module} ({_layer_name(module)}) imports {target} ({_layer_name(target)})"
        for module, targets in sorted(_graph().items())
        for target in sorted(targets)
        if layer(target) > layer(module)
    ]
    assert upward == []


def test_the_request_vocabulary_imports_nothing_of_the_package():
    assert _graph()["query"] == set()


def test_nothing_of_the_package_imports_its_testing_helpers():
    assert [
        f"{module} imports {target}"
        for module, targets in sorted(_graph().items())
        if module.split(".")[0] != "testing"
        for target in sorted(targets)
        if target.split(".")[0] == "testing"
    ] == []
