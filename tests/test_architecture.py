"""The package's modules import only downward: no cycle, lazy imports included, and the engine
never imports the pytest layer (docs/architecture.md)."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "pytest_policysafety"
#: The pytest layer: hooks, options, the decorator's test and its body, fixtures' helpers.
PYTEST_LAYER = {
    "pytest_policysafety.plugin",
    "pytest_policysafety.options",
    "pytest_policysafety.decorator",
    "pytest_policysafety.spec_item",
    "pytest_policysafety.policy_fixture",
    "pytest_policysafety.progress",
    "pytest_policysafety.interrupts",
    "pytest_policysafety.refine.session",
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports, at the top or inside functions; imports under
    ``if TYPE_CHECKING:`` are left out (they never run)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        typing_only = {
            id(n)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node)
        }
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(tree):
            if id(node) in typing_only or not isinstance(node, ast.ImportFrom) or not node.level:
                continue
            base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
            for candidate in [target, *(f"{target}.{a.name}" for a in node.names)]:
                if candidate in modules and candidate != name:
                    graph[name].add(candidate)
    # the package's __getattr__ imports its exports on first use; nothing imports the package back
    graph["pytest_policysafety"] = set()
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_has_no_import_cycle():
    assert cycles(import_graph()) == []


def test_cycles_finds_a_cycle():  # the check above could not fail if this did not
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_engine_never_imports_the_pytest_layer():
    graph = import_graph()
    assert PYTEST_LAYER <= set(graph)
    upward = {m: sorted(graph[m] & PYTEST_LAYER) for m in graph if m not in PYTEST_LAYER}
    assert {m: up for m, up in upward.items() if up} == {}
