"""The library's shape: one direction of imports (no cycle, no layer importing a higher one), and every
docstring example runs as written (the example is the contract)."""

import ast
import doctest
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dmm_rl"
# Lower layers never import higher ones. The library a TorchRL user imports: the penalty core, the memory,
# the transforms (and exploration, failure logs). The harness: the run layer, the agents, comparisons, the
# tasks, the commands. Each subpackage is one layer, so the folders show the layers.
LAYERS = [
    ["validation", "atomic", "greedy", "kernels", "private_api", "shared", "metrics"],
    ["memory"],
    ["penalty", "transforms", "exploration", "failure_log"],
    ["runs"],
    ["agents"],
    ["comparison"],
    ["experiments"],
    ["compare", "cli"],
]
LIBRARY = {name for names in LAYERS[:3] for name in names}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports() -> dict[str, set[str]]:
    """Every dmm_rl module -> the dmm_rl modules it imports (at the top or inside a function)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        tree = ast.parse(path.read_text())
        typing_only = {  # `if TYPE_CHECKING:` imports name a type for the checker, not a runtime dependency
            id(n)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING"
            for stmt in node.body
            for n in ast.walk(stmt)
        }
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    found.add(full if full in modules else node.module)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else None
    return next(i for i, names in enumerate(LAYERS) if top in names)


def test_imports_have_no_cycle():
    graph = imports()
    done: set[str] = set()

    def visit(name: str, path: list[str]) -> None:
        for dep in graph[name]:
            assert dep not in path, "import cycle: " + " -> ".join([*path, dep])
            if dep not in done:
                visit(dep, [*path, dep])
        done.add(name)

    for name in graph:
        visit(name, [name])


def test_no_module_imports_a_higher_layer():
    upward = [
        f"{name} imports {dep}"
        for name, deps in imports().items()
        if name != "dmm_rl"  # the package itself re-exports the public names
        for dep in deps
        if dep != "dmm_rl" and layer(dep) > layer(name)
    ]
    assert not upward, upward


def test_the_library_needs_nothing_of_the_harness():
    """What a TorchRL user imports (the first three layers) imports nothing of the harness."""
    graph = imports()
    library = [m for m in graph if m.split(".")[1:2] and m.split(".")[1] in LIBRARY]
    assert library and not [(m, d) for m in library for d in graph[m] if layer(d) >= 3]


@pytest.mark.parametrize(
    "module",
    [
        "dmm_rl.memory",
        "dmm_rl.penalty",
        "dmm_rl.greedy",
        "dmm_rl.exploration",
        "dmm_rl.failure_log",
        "dmm_rl.transforms.recorder",
        "dmm_rl.transforms.reward",
    ],
)
def test_docstring_examples_run(module, monkeypatch):
    monkeypatch.chdir(PACKAGE.parent)  # the examples name files of the repository
    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
