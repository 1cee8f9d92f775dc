"""The layering guard: each layer imports only what sits below it, proved by parsing imports.

Every module of the package is parsed with :mod:`ast`; every import counts, absolute or
relative (resolved against the module's package), at the top, inside a function, under
``if TYPE_CHECKING:`` or as ``importlib.import_module("…")`` with a literal name. The rules:

* ``exotune.core`` is a library first: the standard library, numpy, scipy, scikit-learn and
  scikit-optimize, nothing of the server, device, CLI or interchange formats.
* ``exotune.interchange`` may build on the core, never on the server, device or CLI.
* ``exotune.device`` runs on the exoskeleton: nothing of the server or the CLI.
* The server's services, jobs and database layer know no HTTP: no FastAPI, no Starlette,
  nothing of ``exotune.server.api``.
* Neither the server nor the device ever imports ``exotune.conformance``: the conformance kit
  makes the documents a server must never serve (tampered, out of Ω, for another device).

The CLI is matched as ``exotune.cli`` (module or package) and ``exotune.cli_*`` alike.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import exotune

PACKAGE = Path(exotune.__file__).parent
#: The only third-party packages the core may import (by import name).
CORE_THIRD_PARTY = frozenset({"numpy", "scipy", "sklearn", "skopt"})
#: Frameworks the core must never load, not even through another package (the old guard's list).
FRAMEWORKS = frozenset(
    {
        "fastapi",
        "starlette",
        "sqlalchemy",
        "alembic",
        "pydantic",
        "pydantic_settings",
        "httpx",
        "celery",
        "redis",
        "paho",
        "typer",
        "rich",
        "pandas",
        "pyarrow",
    }
)
SERVER, DEVICE, INTERCHANGE = "exotune.server", "exotune.device", "exotune.interchange"
CONFORMANCE = "exotune.conformance"
HTTP_LAYER = ("fastapi", "starlette", "exotune.server.api")
NO_HTTP = ("exotune.server.services", "exotune.server.jobs", "exotune.server.db")


@dataclass(frozen=True, slots=True)
class Import:
    """One imported module name, with where it is imported."""

    name: str
    module: str
    line: int

    def __str__(self) -> str:
        return f"{self.module} (line {self.line}) imports {self.name}"


def is_within(name: str, package: str) -> bool:
    """True when ``name`` is ``package`` or one of its submodules."""
    return name == package or name.startswith(package + ".")


def is_cli(name: str) -> bool:
    """True for the CLI in either form: the ``exotune.cli`` package or an ``exotune.cli_*``."""
    return is_within(name, "exotune.cli") or name.startswith("exotune.cli_")


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute name of ``from <level dots><target> import …`` inside ``module``."""
    if level == 0:
        return target or ""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    if level - 1 > len(parts) - 1:
        raise ValueError(f"{module}: a relative import goes above the top-level package")
    base = parts[: len(parts) - (level - 1)]
    return ".".join([*base, target] if target else base)


def imports_in(source: str, module: str, *, is_package: bool = False) -> Iterator[Import]:
    """Every module name ``source`` (the text of ``module``) imports, anywhere in the file.

    ``from a import b`` yields ``a`` and ``a.b`` (``b`` may be a submodule); a relative
    import is resolved against the module's package.
    """
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(alias.name, module, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node.level, node.module)
            yield Import(base, module, node.lineno)
            for alias in node.names:
                if alias.name != "*":
                    yield Import(f"{base}.{alias.name}", module, node.lineno)
        elif isinstance(node, ast.Call) and _is_dynamic_import(node.func):
            first = node.args[0] if node.args else None
            if isinstance(first, ast.Constant) and isinstance(first.value, str):
                yield Import(first.value, module, node.lineno)


def _is_dynamic_import(func: ast.expr) -> bool:
    """``importlib.import_module(…)``, ``import_module(…)`` or ``__import__(…)``."""
    if isinstance(func, ast.Attribute):
        return func.attr == "import_module"
    return isinstance(func, ast.Name) and func.id in ("import_module", "__import__")


def module_files() -> list[tuple[str, Path]]:
    """(dotted name, path) of every Python module of the installed package."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found.append((name, path))
    return found


def all_imports(package: str) -> list[Import]:
    """Every import of every module in ``package`` (its own name included)."""
    out: list[Import] = []
    for name, path in module_files():
        if is_within(name, package):
            source = path.read_text(encoding="utf-8")
            out.extend(imports_in(source, name, is_package=path.name == "__init__.py"))
    return out


def core_problem(name: str) -> str | None:
    """Why the core may not import ``name``, or None when it may."""
    root = name.split(".")[0]
    if root == "exotune":
        if is_within(name, "exotune.core") or name == "exotune" or name.startswith("exotune.__"):
            return None  # the core, or the package's own attributes (``__version__``)
        return "the core imports nothing of the other layers"
    if root in sys.stdlib_module_names or root in CORE_THIRD_PARTY:
        return None
    return "the core imports only the standard library, numpy, scipy, sklearn and skopt"


def interchange_problem(name: str) -> str | None:
    """Why ``exotune.interchange`` may not import ``name``, or None."""
    if is_within(name, SERVER) or is_within(name, DEVICE) or is_cli(name):
        return "interchange builds on the core only, never on the server, device or CLI"
    return None


def device_problem(name: str) -> str | None:
    """Why ``exotune.device`` may not import ``name``, or None."""
    if is_within(name, SERVER) or is_cli(name):
        return "the device runs without the server and the CLI"
    return server_problem(name)


def server_problem(name: str) -> str | None:
    """Why the server (or the device) may not import ``name``, or None."""
    if is_within(name, CONFORMANCE):
        return "the conformance kit makes hostile documents: production code never loads it"
    return None


def http_problem(name: str) -> str | None:
    """Why a service, job or database module may not import ``name``, or None."""
    if any(is_within(name, layer) for layer in HTTP_LAYER):
        return "services, jobs and the database layer know no HTTP"
    return None


RULES = [
    ("exotune.core", core_problem),
    (INTERCHANGE, interchange_problem),
    (DEVICE, device_problem),
    *((package, http_problem) for package in NO_HTTP),
    (SERVER, server_problem),  # after its subpackages' own rules (the self-tests take the first)
]


def violations(package: str, imports: list[Import]) -> list[str]:
    """The imports that break ``package``'s rule, one line each."""
    rule = dict(RULES)[package]
    return [f"{i}: {why}" for i in imports if (why := rule(i.name)) is not None]


@pytest.mark.parametrize("package", [p for p, _ in RULES])
def test_each_layer_imports_only_what_it_may(package: str) -> None:
    imports = all_imports(package)
    assert len(imports) > 5, f"no imports found in {package}: is the guard looking elsewhere?"
    assert violations(package, imports) == []


def test_core_imports_only_numeric_libraries() -> None:
    files = [path for name, path in module_files() if is_within(name, "exotune.core")]
    assert len(files) > 5
    roots = {i.name.split(".")[0] for i in all_imports("exotune.core")}
    assert not roots & FRAMEWORKS, sorted(roots & FRAMEWORKS)
    assert CORE_THIRD_PARTY & roots == {"numpy", "scipy", "sklearn", "skopt"}


def test_importing_the_core_loads_no_other_layer() -> None:
    """Every core module, imported in a fresh interpreter, loads nothing of the other layers.

    This catches what parsing cannot see (an import through a third-party package). The
    frameworks are checked by parsing only: scikit-learn itself may load ``rich``.
    """
    modules = [name for name, _ in module_files() if is_within(name, "exotune.core")]
    script = textwrap.dedent(
        f"""
        import importlib, sys
        for name in {modules!r}:
            importlib.import_module(name)
        print("\\n".join(m for m in sys.modules if m.startswith("exotune.")))
        """
    )
    run = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=120
    )
    loaded = run.stdout.split()
    assert "exotune.core.events" in loaded
    assert [m for m in loaded if not is_within(m, "exotune.core")] == []


# The guard checks itself: each rule catches a violation written as the old text search
# could not see it (a relative import, one inside a function, one under TYPE_CHECKING).
SELF_TESTS = [
    ("exotune.core.events", False, "from ..server import settings", "exotune.server"),
    ("exotune.core.tuning", True, "from ...device.spool import Spool", "exotune.device.spool"),
    ("exotune.core.fsm", False, "def f():\n    from .. import interchange", "exotune.interchange"),
    (
        "exotune.core.fsm",
        False,
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..cli_import import x",
        "exotune.cli_import",
    ),
    ("exotune.core.fsm", False, "import pandas as pd", "pandas"),
    ("exotune.core.fsm", False, "import importlib\nimportlib.import_module('httpx')", "httpx"),
    ("exotune.device.live", False, "from ..cli.common import stdout", "exotune.cli.common"),
    ("exotune.device.live", False, "from ..server.push import hub", "exotune.server.push"),
    ("exotune.interchange.parquet", False, "from ..device import spool", "exotune.device"),
    ("exotune.interchange.parquet", False, "from .. import cli", "exotune.cli"),
    ("exotune.server.services.ingest", False, "from ..api import deps", "exotune.server.api"),
    ("exotune.server.api.twin", False, "from ...conformance import documents", CONFORMANCE),
    ("exotune.device.client", False, "def f():\n    import exotune.conformance", CONFORMANCE),
    ("exotune.server.jobs.runner", False, "from starlette.requests import Request", "starlette"),
    ("exotune.server.db.models", False, "def f():\n    import fastapi", "fastapi"),
]


@pytest.mark.parametrize(("module", "is_package", "source", "caught"), SELF_TESTS)
def test_the_guard_catches_a_hidden_violation(
    module: str, is_package: bool, source: str, caught: str
) -> None:
    package = next(p for p, _ in RULES if is_within(module, p))
    imports = list(imports_in(source, module, is_package=is_package))
    assert any(caught in line for line in violations(package, imports)), imports


def test_relative_imports_resolve_against_the_package() -> None:
    names = {i.name for i in imports_in("from . import a\nfrom ..b import c", "x.y.z")}
    assert names == {"x.y", "x.y.a", "x.b", "x.b.c"}
    names = {i.name for i in imports_in("from . import a", "x.y", is_package=True)}
    assert names == {"x.y", "x.y.a"}
    allowed = "from ..trial import Trial\nfrom .schema import COLUMNS\nimport numpy as np"
    assert violations("exotune.core", list(imports_in(allowed, "exotune.core.trialio.read"))) == []
