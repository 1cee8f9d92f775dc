"""No import cycles in the package: its module graph, parsed from the source, has none.

Every import counts: absolute and relative, at module level, under ``if TYPE_CHECKING:`` and
inside functions (a function-local import back into the package is a cycle postponed, not
one untied). ``from package import name`` leads to ``package.name`` when that is a module,
else to ``package`` (whose ``__init__`` defines the name); importing a module is not
counted as importing its parent packages, so a package's ``__init__`` may import its own
modules.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import exotune

ROOT = Path(exotune.__file__).parent
PACKAGE = "exotune"

#: Cycles known today, each the set of modules of one strongly connected component; the
#: test fails on any other cycle, and on a known one that is gone (remove it here then).
KNOWN_CYCLES: frozenset[frozenset[str]] = frozenset()


def module_name(path: Path) -> str:
    """``exotune.server.push.hub`` for ``…/server/push/hub.py``; a package without ``__init__``."""
    parts = (PACKAGE, *path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    """Every module of the package, by name."""
    return {module_name(path): path for path in sorted(ROOT.rglob("*.py"))}


def imported(name: str, path: Path, known: dict[str, Path]) -> Iterator[str]:
    """The package's modules that the module ``name`` (at ``path``) imports anywhere in it."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield from _existing(alias.name, known)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join([*base, node.module] if node.module else base)
            else:
                source = node.module or ""
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                yield from _existing(submodule if submodule in known else source, known)


def _existing(dotted: str, known: dict[str, Path]) -> Iterator[str]:
    """``dotted``, or the longest module of the package it names something in (else nothing)."""
    parts = dotted.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in known:
            yield candidate
            return
        parts.pop()


def import_graph() -> dict[str, set[str]]:
    """Each module of the package → the package's modules it imports (itself left out)."""
    known = modules()
    return {
        name: {target for target in imported(name, path, known) if target != name}
        for name, path in known.items()
    }


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            for successor in successors:
                if successor not in index:
                    index[successor] = low[successor] = len(index)
                    stack.append(successor)
                    on_stack.add(successor)
                    work.append((successor, iter(sorted(graph[successor]))))
                    break
                if successor in on_stack:
                    low[node] = min(low[node], index[successor])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = set()
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.add(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(frozenset(component))
    return found


def describe(component: frozenset[str], graph: dict[str, set[str]]) -> str:
    """The component's modules, each with the imports that keep it in the cycle."""
    lines = [f"cycle of {len(component)} modules:"]
    for name in sorted(component):
        lines.append(f"  {name} -> {', '.join(sorted(graph[name] & component))}")
    return "\n".join(lines)


def test_the_graph_sees_every_kind_of_import() -> None:
    graph = import_graph()
    assert len(graph) > 50
    # relative, from a package's __init__ to its module
    assert "exotune.server.push.hub" in graph["exotune.server.push"]
    # relative with a parent (``from ..errors import …``)
    assert "exotune.server.errors" in graph["exotune.server.push.hub"]


def test_the_cycle_finder_finds_cycles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert cycles(graph) == [frozenset({"a", "b", "c"})]


def test_the_package_has_no_import_cycles() -> None:
    graph = import_graph()
    found = set(cycles(graph))
    new = sorted(found - KNOWN_CYCLES, key=sorted)
    assert not new, "import cycles:\n" + "\n".join(describe(c, graph) for c in new)
    gone = sorted(KNOWN_CYCLES - found, key=sorted)
    assert not gone, f"no longer cycles, remove them from KNOWN_CYCLES: {[sorted(c) for c in gone]}"
