"""The cli package's layering: ``common`` imports no other cli module, and there is no cycle.

Imports are parsed with :mod:`ast`, not searched as text: absolute and relative ones, at
the top of a module, inside a function and under ``TYPE_CHECKING`` alike.
"""

from __future__ import annotations

import ast
from collections.abc import Mapping, Set
from pathlib import Path

import exotune.cli

PACKAGE = "exotune.cli"
FOLDER = Path(exotune.cli.__file__).parent


def module_of(path: Path) -> str:
    """The dotted name of a file of the package."""
    parts = path.relative_to(FOLDER).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join((PACKAGE, *parts))


MODULES = {module_of(p): p for p in sorted(FOLDER.rglob("*.py"))}


def imports_of(source: str, module: str, *, is_package: bool = False) -> list[tuple[str, bool]]:
    """(what is imported, inside a function?) for every name an import statement imports.

    Relative imports are resolved against ``module``; ``from X import y`` yields ``X.y``
    (``y`` is a submodule of ``X`` or a name defined in ``X``).
    """
    package = module if is_package else module.rpartition(".")[0]
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                found.extend((alias.name, in_function) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - child.level + 1])
                    target = f"{base}.{child.module}" if child.module else base
                else:
                    target = child.module or ""
                found.extend((f"{target}.{alias.name}", in_function) for alias in child.names)
            visit(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef))

    visit(ast.parse(source), False)
    return found


def cli_imports(module: str, modules: Set[str]) -> list[tuple[str, bool]]:
    """The cli modules ``module`` imports: for each name imported, the module that holds it."""
    path = MODULES[module]
    found = []
    for target, in_function in imports_of(
        path.read_text("utf-8"), module, is_package=path.name == "__init__.py"
    ):
        owners = [m for m in modules if target == m or target.startswith(m + ".")]
        owner = max(owners, key=len, default=None)
        if owner is not None and owner != module:
            found.append((owner, in_function))
    return found


def find_cycle(graph: Mapping[str, Set[str]]) -> list[str] | None:
    """One cycle of the graph as a path that returns to its start, or None."""
    done: set[str] = set()

    def walk(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return path[path.index(node) :] + [node]
        if node in done:
            return None
        for successor in sorted(graph.get(node, ())):
            cycle = walk(successor, [*path, node])
            if cycle is not None:
                return cycle
        done.add(node)
        return None

    for start in sorted(graph):
        cycle = walk(start, [])
        if cycle is not None:
            return cycle
    return None


GRAPH = {m: {target for target, _ in cli_imports(m, MODULES.keys())} for m in MODULES}


def test_the_parser_resolves_relative_and_function_local_imports() -> None:
    source = (
        "from .common import stdout\n"
        "from . import thresholds\n"
        "import exotune.cli.archive\n"
        "def f():\n"
        "    from ..server.db import engine\n"
    )
    assert imports_of(source, "exotune.cli.device") == [
        ("exotune.cli.common.stdout", False),
        ("exotune.cli.thresholds", False),
        ("exotune.cli.archive", False),
        ("exotune.server.db.engine", True),
    ]
    assert imports_of("from .common import x\n", "exotune.cli", is_package=True) == [
        ("exotune.cli.common.x", False)
    ]


def test_a_name_of_the_package_is_an_import_of_its_init() -> None:
    found = imports_of("from . import app, common\n", "exotune.cli.device")
    owners = {
        max((m for m in MODULES if t == m or t.startswith(m + ".")), key=len) for t, _ in found
    }
    assert owners == {PACKAGE, "exotune.cli.common"}


def test_find_cycle_finds_one() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_graph_holds_the_package() -> None:
    assert "exotune.cli.common" in MODULES
    assert "exotune.cli.common" in GRAPH["exotune.cli.thresholds"]  # relative imports resolved
    assert "exotune.cli.trial_import" in GRAPH[PACKAGE]  # __init__ builds the app from them


def test_common_imports_no_other_cli_module() -> None:
    assert GRAPH["exotune.cli.common"] == set()


def test_the_cli_modules_import_each_other_without_a_cycle() -> None:
    assert find_cycle(GRAPH) is None


def test_no_cli_module_is_imported_inside_a_function() -> None:
    """A function-local import of a cli module is how a cycle hides; they all import at the top."""
    local = {
        (module, target)
        for module in MODULES
        for target, in_function in cli_imports(module, MODULES.keys())
        if in_function
    }
    assert local == set()
