"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# pytest-xdist's workers start with COLUMNS=80 and LINES=24 in their environment (a plain
# pytest process has neither). rich fixes a console's width from COLUMNS when the console is
# made, at import, so every table the CLI prints in a worker would be cut at 80 columns and
# a test's own COLUMNS (CliRunner env) would be ignored: the workers run as a plain process does.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for name in ("COLUMNS", "LINES"):
        os.environ.pop(name, None)

# One person plays every clinician in most tests: they propose a set (or start its tuning job)
# and sign it. The server's default refuses that (a second clinician signs: issue 17), so the
# tests' servers and Settings allow it unless a test says otherwise; the rule itself is tested
# with it off (tests/api/test_four_eyes.py) and the default is checked there too.
os.environ.setdefault("EXOTUNE_ALLOW_SELF_APPROVAL", "true")

TESTS = Path(__file__).parent
DATA_DIR = TESTS / "data"
# `make unit` hands whole files to its pytest-xdist workers in collection order
# (--dist loadfile --no-loadscope-reorder): the folders of the longest files come first, so no
# worker starts a long file while the others are about to run out of work.
SLOWEST_FIRST = ("reliability", "browser")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Collect the slowest folders first (a stable sort: the order within a folder stays)."""

    def rank(item: pytest.Item) -> int:
        folder = item.path.relative_to(TESTS).parts[0] if item.path.is_relative_to(TESTS) else ""
        return SLOWEST_FIRST.index(folder) if folder in SLOWEST_FIRST else len(SLOWEST_FIRST)

    items.sort(key=rank)


@pytest.fixture
def data_dir() -> Path:
    """Folder of the test data files (with their provenance lines)."""
    return DATA_DIR
