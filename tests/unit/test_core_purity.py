"""The core is a library first: it imports no web, database or validation frameworks."""

from __future__ import annotations

import ast
from pathlib import Path

import exotune.core

FORBIDDEN = {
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
}
CORE = Path(exotune.core.__file__).parent


def imported_roots(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_core_imports_only_numeric_libraries() -> None:
    files = sorted(CORE.rglob("*.py"))
    assert len(files) > 5
    for path in files:
        bad = imported_roots(path) & FORBIDDEN
        assert not bad, f"{path.relative_to(CORE)} imports {sorted(bad)}"


def test_core_does_not_import_the_server_or_cli() -> None:
    for path in sorted(CORE.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        for other in ("exotune.server", "exotune.cli", "exotune.device"):
            assert other not in text, f"{path.relative_to(CORE)} refers to {other}"
